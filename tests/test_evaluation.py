"""Evaluation: success counting on scripted episodes with known outcomes, Wilson intervals, Table II's shape,
the hand-written baseline task definition, and the re-evaluation schedule."""

from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pytest
from dagster import AssetKey, build_schedule_context

from maptca.baselines.handwritten import hand_written_reply
from maptca.eval.compare import pick_recorded
from maptca.eval.report import METHODS, PAPER_TABLE, method_report, table_ii, table_markdown, wilson
from maptca.planner.reward import to_pa_steps
from maptca.sim.env import BimanualEnv, EnvConfig
from maptca.sim.plans import reference_plan
from maptca.sim.tasks import VARIANTS, variant
from maptca.teleop.scripted import ScriptedOperator

LH1_KEYS = [s.key for s in reference_plan("lh1")]


class _LetsGoMidMove(ScriptedOperator):
    """The scripted operator, except that the left hand opens half-way through carrying its fruit."""

    def skill(self, step):
        if step.key != "left/move/obj_a":
            yield from super().skill(step)
            return
        for i, (pos, quat, closure) in enumerate(super().skill(step)):
            yield pos, quat, closure if i < 15 else 0.0


def _scripted_outcome(operator_cls, seed: int) -> np.ndarray:
    """The env's per-step success after the operator performed LH#1's reference plan (what evaluation reads)."""
    env = BimanualEnv(EnvConfig(task="lh1", action_mode="task"), plan=reference_plan("lh1"))
    try:
        env.reset(seed=seed)
        operator_cls(env).run_steps(reference_plan("lh1"), record=False)
        return np.array([env.pa_done[k] for k in LH1_KEYS])
    finally:
        env.close()


def test_success_counting_on_scripted_episodes_with_known_outcomes():
    full = _scripted_outcome(ScriptedOperator, seed=0)
    dropped = _scripted_outcome(_LetsGoMidMove, seed=0)
    assert full.all(), dict(zip(LH1_KEYS, full))
    # the left fruit falls during its move: its grasp and lift count, its move and release do not; the right
    # arm still does all of its PAs (it waits for the left's release step to finish, not to succeed)
    by_key = dict(zip(LH1_KEYS, dropped))
    assert by_key["left/grasp/obj_a"] and by_key["left/lift/obj_a"]
    assert not by_key["left/move/obj_a"] and not by_key["left/release/obj_a"]
    report = method_report(LH1_KEYS, np.stack([full, dropped, full]), "lh1")
    cols = report["columns"]
    assert cols["Grasp fruit"]["success"] == 3 and cols["Lift fruit"]["success"] == 3
    assert cols["Move fruit"]["success"] == 2 and cols["Move fruit"]["per_arm"]["left"] == 2
    assert cols["Release fruit"]["success"] == 2 and cols["Release fruit"]["n"] == 3
    assert report["steps"]["left/move/obj_a"]["success"] == 2
    assert report["steps"]["right/move/obj_b"]["success"] == int(2 + by_key["right/move/obj_b"])
    assert report["table_average"] == pytest.approx((3 + 3 + 2 + 2) / 12)
    assert report["task_success"] == pytest.approx(2 / 3)


def test_wilson_interval_matches_hand_computed_values():
    lo, hi = wilson(20, 25)
    assert (lo, hi) == pytest.approx((0.6087, 0.9114), abs=1e-4)
    z2 = 1.959964 ** 2
    assert wilson(0, 10) == pytest.approx((0.0, z2 / (10 + z2)))
    assert wilson(25, 25) == pytest.approx((25 / (25 + z2), 1.0))
    with pytest.raises(ValueError, match="successes=26, n=25"):
        wilson(26, 25)


def test_report_rejects_a_done_matrix_of_the_wrong_shape():
    with pytest.raises(ValueError, match=r"got shape \(3, 2\)"):
        method_report(LH1_KEYS, np.ones((3, 2), bool), "lh1")
    with pytest.raises(ValueError, match="'lh9'"):
        method_report(LH1_KEYS, np.ones((3, 8), bool), "lh9")


def test_table_ii_has_the_papers_shape():
    rng = np.random.default_rng(0)
    reports = {}
    for partition in VARIANTS:
        keys = [s.key for s in to_pa_steps(hand_written_reply(variant(partition)[0]))]
        reports[partition] = {m: method_report(keys, rng.random((25, len(keys))) > 0.3, partition) for m in METHODS}
    table = table_ii(reports)
    assert list(table["partitions"]) == list(PAPER_TABLE)   # the paper's six blocks
    for partition, block in table["partitions"].items():
        assert list(block["cells"]) == list(METHODS)
        assert [len(block["cells"][m]) for m in METHODS] == [len(PAPER_TABLE[partition][m]) for m in METHODS] == [4] * 3
        assert all(c["n"] == 25 for m in METHODS for c in block["cells"][m])
    assert set(table["averages"]) == {"LH#1-4", "unseen"}
    assert table["averages"]["LH#1-4"]["paper"]["MAP-TCA"] == pytest.approx(0.8675)
    assert table["averages"]["unseen"]["paper"]["MAP-TCA"] == pytest.approx(0.655)
    assert table["averages"]["unseen"]["paper"]["TCA"] is None   # the paper's "Fail"
    md = table_markdown(table)
    assert sum(line.startswith("| MAP-TCA |") for line in md.splitlines()) == 6 and "Push drawer" in md
    assert "unstable simulation" not in md   # no episode was cut short: no line about it
    json.dumps(table)   # JSON-serialisable as written by table_ii
    reports["lh2"]["TCA"]["sim_unstable_episodes"] = 2
    md = table_markdown(table_ii(reports))
    (line,) = [line for line in md.splitlines() if "unstable simulation" in line]
    assert line.endswith(", ".join(f"{m} {2 if m == 'TCA' else 0}" for m in METHODS))


def test_hand_written_reward_is_the_reference_plan_with_fixed_numbers():
    reply = hand_written_reply("lh2")
    assert [s.id for s in reply.steps] == [s.key for s in reference_plan("lh2")]
    assert {r.step for r in reply.rewards} == {s.id for s in reply.steps}
    # one lift height for every object: the same offset over where each object stood
    lifts = [r.goal.position[2] for r in reply.rewards if "/lift/" in r.step]
    assert len(lifts) == 2 and all(z > 0.8 for z in lifts)
    with pytest.raises(ValueError, match="'lh3_mirror'"):
        hand_written_reply("lh3_mirror")


def test_recorded_episodes_are_failures_first():
    done = np.array([[1, 1], [0, 1], [1, 1], [0, 0]], bool)
    assert pick_recorded([10, 11, 12, 13], done, 3) == [11, 13, 10]
    assert pick_recorded([10, 12], done[[0, 2]], 2) == [10, 12]


def test_reevaluation_schedule_selects_only_evaluation_assets_on_fresh_seeds():
    from assets_defs.evaluation import DEFAULT_SEED, daily_reevaluation, reevaluation_job, table_ii as table_asset
    from pipelines.definitions import defs

    job = defs.get_job_def(reevaluation_job.name)
    assert set(job.asset_layer.executable_asset_keys) == {AssetKey("eval_report")}
    assert table_asset.automation_conditions_by_key[AssetKey("table_ii")] is not None   # follows its reports
    seeds = set()
    for day in (dt.datetime(2026, 12, 13, 3, tzinfo=dt.timezone.utc), dt.datetime(2026, 12, 14, 3, tzinfo=dt.timezone.utc)):
        requests = list(daily_reevaluation(build_schedule_context(scheduled_execution_time=day)))
        assert sorted(r.partition_key for r in requests) == sorted(VARIANTS)
        day_seeds = {r.run_config["ops"]["eval_report"]["config"]["seed"] for r in requests}
        assert len(day_seeds) == 1 and DEFAULT_SEED not in day_seeds   # one shared seed set per day, fresh
        seeds |= day_seeds
        assert all(set(r.run_config["ops"]) == {"eval_report"} for r in requests)
    assert len(seeds) == 2
    assert defs.get_schedule_def("daily_reevaluation").cron_schedule == "0 3 * * *"


def test_rerun_recording_marks_when_each_pa_succeeded(tmp_path):
    """A scripted episode whose left move fails, traced as evaluation traces it and written as a recording:
    the recording's per-PA series and text log say which PAs succeeded, and when."""
    import rerun as rr

    from maptca.eval.rollout import EpisodeTrace
    from maptca.viz.rerun_eval import write_eval_recording

    env = BimanualEnv(EnvConfig(task="lh1", action_mode="task"), plan=reference_plan("lh1"))
    frames = []

    def capture():
        d = env.data
        frames.append((d.qpos[env.h.robot.qpos].copy(), np.stack([d.xpos[env.h.body_id[b]] for b in env.h.task_bodies]),
                       {a: (s.key if (s := env.active_step(a)) else None) for a in ("left", "right")},
                       np.array([env.pa_done[k] for k in LH1_KEYS])))
        return {}

    try:
        env.reset(seed=0)
        _LetsGoMidMove(env, frame_extras=capture).run_steps(reference_plan("lh1"))
        bodies = list(env.h.task_bodies)
    finally:
        env.close()
    trace = EpisodeTrace("lh1", 0, LH1_KEYS, bodies, np.stack([f[0] for f in frames]), np.stack([f[1] for f in frames]),
                         [f[2] for f in frames], np.stack([f[3] for f in frames]), np.zeros(len(frames)))
    out = write_eval_recording([("scripted lh1", trace)], tmp_path / "rec" / "scripted.rrd")
    assert out["frames"] == len(frames) and not list((tmp_path / "rec").glob(".*tmp*"))
    table = rr.dataframe.load_recording(out["path"]).view(index="step", contents="/**").select().read_all()

    def series(entity: str) -> np.ndarray:
        col = table.column(f"/{entity}:Scalars:scalars").to_pylist()
        return np.array([v[0] for v in col if v is not None])

    lift, move = series("plan/left/lift/obj_a"), series("plan/left/move/obj_a")
    assert len(lift) == len(frames) and lift[0] == 0 and lift[-1] == 1   # marked once it succeeded
    assert move.max() == 0
    # the left arm was on grasp, lift, move in turn, and the env keeps it on the failed move (index 2)
    assert {0.0, 1.0, 2.0} <= set(series("active/left")) and 3.0 not in set(series("active/left"))
    texts = [t[0] for t in table.column("/episode:TextLog:text").to_pylist() if t]
    assert "left/lift/obj_a succeeded" in texts
    assert any(t.startswith("scripted lh1: failed:") and "left/move/obj_a" in t for t in texts)
