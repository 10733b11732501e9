"""The push expert (`maptca.train.push_expert`) on real smoke LH demos of lh2, whose plan ends in a free push
(the drawer): a "by_step" ensemble drives each arm by the member its active plan step is routed to, the one
with the pushing hands reading the wider frame; the BC stage trains the expert, offers it on the best
candidate's pushes, keeps it where it validates higher, and DA-PPO tunes it."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from maptca.train.bc import BCConfig
from maptca.train.build import build_policy, embed_plan
from maptca.train.checkpoint import load_policy, save_policy
from maptca.train.demos import load_lh_demo, to_samples

SIZES = {"window": 2, "d_model": 32, "n_heads": 4}   # the smoke preset's


@pytest.fixture(scope="module")
def lh2(task_data):
    """lh2's smoke inputs (the scripted operator's demos of the composer plan), and a policy of the same sizes
    trained on nothing that sees its pushing hands, with the demos' samples read as it reads them."""
    t = task_data("lh2", SIZES, scripted=True)
    d = t.data
    t.hand_episodes = load_lh_demo(d.lh_demo_root, d.task, d.horizon, d.pa_steps, push_hands=True)
    torch.manual_seed(1)
    t.hands = build_policy(t.hand_episodes, d.reply, embed_plan(d.reply, d.objects, t.embedder),
                           {**SIZES, "push_hands": True})
    S, W = t.policy.config.max_plan_steps, t.policy.config.window
    t.hand_samples = to_samples(t.hand_episodes, W, S)
    return t


def test_push_routes_send_each_push_to_the_expert_and_nothing_else():
    from maptca.sim.plans import reference_plan
    from maptca.train.push_expert import push_routes

    plan = reference_plan("lh2")
    push = next(i for i, s in enumerate(plan) if s.pa == "push")
    routes, arms = push_routes(plan, 12)
    assert routes == [int(i == push) for i in range(len(plan))] + [0] * (12 - len(plan))
    assert arms[:len(plan)] == [("left", "right").index(s.arm) for s in plan] and len(arms) == 12
    lh3 = reference_plan("lh3")   # the cup is pushed in the hand (not a free push): the expert's too
    assert push_routes(lh3, 12)[0] == [int(s.pa == "push") for s in lh3] + [0] * (12 - len(lh3))
    assert sum(push_routes(lh3, 12)[0]) == 1
    assert push_routes(reference_plan("lh1"), 12)[0] == [0] * 12
    with pytest.raises(ValueError, match="the plan has 9 steps, more than max_plan_steps 4"):
        push_routes(plan, 4)


def test_the_push_expert_ignores_the_clocks_every_orientation_and_what_no_push_moves():
    """lh3 (the kettle, then the cup the left hand carries and pushes): the kettle's pose, the cup's orientation,
    the time and both clocks; lh2 (both items ride in the drawer it closes): only the orientations and clocks."""
    from maptca.policy.features import push_expert_ignored
    from maptca.sim.plans import reference_plan

    clocks = lambda n: list(range(7 * n, 7 * n + 3))   # the time, then each arm's phase clock
    assert push_expert_ignored(reference_plan("lh3"), ["kettle", "cup"]) == tuple(
        list(range(7)) + [10, 11, 12, 13] + clocks(2))
    assert push_expert_ignored(reference_plan("lh2"), ["obj_a", "obj_b", "drawer"]) == tuple(
        [7 * b + k for b in range(3) for k in range(3, 7)] + clocks(3))
    # a body the VA does not observe moves nothing it holds; with no push every pose is ignored
    assert push_expert_ignored(reference_plan("lh3"), ["kettle"]) == tuple(range(7)) + tuple(clocks(1))
    assert push_expert_ignored(reference_plan("lh1"), ["obj_a", "obj_b"]) == tuple(range(14)) + tuple(clocks(2))


def test_only_an_expert_for_a_carried_push_is_blind():
    """The stage's expert sizes: lh3 (the cup carried, then pushed) ignores `push_expert_ignored`'s features; lh2
    and lh4 (free pushes) read every feature, as their experts were measured."""
    from maptca.policy.features import push_expert_ignored
    from maptca.sim.plans import reference_plan
    from maptca.train.bc_stage import push_expert_sizes

    sizes = {"d_model": 32, "release_hands": False}
    lh3 = push_expert_sizes(reference_plan("lh3"), ["kettle", "cup"], sizes)
    assert lh3 == {**sizes, "push_hands": True, "va_ignored": push_expert_ignored(reference_plan("lh3"), ["kettle", "cup"])}
    assert len(lh3["va_ignored"]) == 14
    for task, bodies in (("lh2", ["obj_a", "obj_b", "drawer"]), ("lh4", ["obj_a", "obj_b", "tray"])):
        assert push_expert_sizes(reference_plan(task), bodies, sizes) == {**sizes, "push_hands": True, "va_ignored": ()}


def test_a_by_step_ensemble_drives_each_arm_by_the_member_its_active_step_is_routed_to(lh2, tmp_path):
    from maptca.eval.cache import policy_digest
    from maptca.policy.ensemble import PUSH_HAND_FEATURES, TCAEnsemble
    from maptca.train.push_expert import push_routes

    plain, hands, s = lh2.policy, lh2.hands, lh2.hand_samples
    S = plain.config.max_plan_steps
    routes, arms = push_routes(lh2.data.pa_steps, S)
    routed = TCAEnsemble([plain, hands], "by_step", routes, arms)
    # the env builds the frame the expert reads; the plain member reads it without the hands
    assert routed.config.push_hands and routed.config.va_dim == plain.config.va_dim + PUSH_HAND_FEATURES
    with torch.no_grad():
        mean, value = routed(s.va, s.progress, s.r_now)
        by_plain = plain(s.va[..., :plain.config.va_dim], s.progress, s.r_now)[0]   # its own space: the first
        by_hands = routed.normalize_action(hands.env_action(hands(s.va, s.progress, s.r_now)[0]))
    active = s.progress[..., 1].numpy() > 0.5
    used = set()
    for row in range(len(mean)):
        for arm, cols in ((0, slice(0, 10)), (1, slice(10, 20))):
            mine = [i for i in range(S) if active[row, i] and arms[i] == arm]
            member = routes[mine[0]] if mine else 0
            used.add(member)
            if member:
                torch.testing.assert_close(mean[row, cols], by_hands[row, cols])
            else:   # to the last bit: where the candidate drives, the routed policy acts as the candidate alone
                assert torch.equal(mean[row, cols], by_plain[row, cols]), (row, arm)
    assert used == {0, 1}   # the demos reach the push: both members drive some frames
    assert value.shape == (len(mean),)
    save_policy(routed, tmp_path / "routed.pt", {"method": "bc"})   # one file, members' configs and routes kept
    loaded, _ = load_policy(tmp_path / "routed.pt")
    assert loaded.combine == "by_step" and loaded.routes.tolist() == routes
    assert [c.push_hands for c in loaded.member_configs] == [False, True]
    assert policy_digest(loaded) == policy_digest(routed)
    with torch.no_grad():
        torch.testing.assert_close(loaded(s.va, s.progress, s.r_now)[0], mean)
    other = [1 - r if i < len(lh2.data.pa_steps) else r for i, r in enumerate(routes)]
    assert policy_digest(TCAEnsemble([plain, hands], "by_step", other, arms)) != policy_digest(routed)
    for kwargs, message in (({"routes": routes[:-1], "row_arms": arms}, "one entry per plan row"),
                            ({"routes": [2] * S, "row_arms": arms}, "member indices in \\[0, 2\\)"),
                            ({"routes": routes, "row_arms": [3] * S}, "arm indices in \\[0, 2\\)"),
                            ({}, "one entry per plan row")):
        with pytest.raises(ValueError, match=message):
            TCAEnsemble([plain, hands], "by_step", **kwargs)
    with pytest.raises(ValueError, match="apply to combine 'by_step' only; got 'mean'"):
        TCAEnsemble([plain, hands], "mean", routes, arms)
    wide = build_policy(lh2.hand_episodes, lh2.data.reply, embed_plan(lh2.data.reply, lh2.data.objects, lh2.embedder),
                        {**SIZES, "push_hands": True, "d_model": 16})
    with pytest.raises(ValueError, match="member 1 has d_model=16 where member 0 has 32"):
        TCAEnsemble([plain, wide], "by_step", routes, arms)


def test_bc_stage_keeps_the_push_expert_where_it_validates_higher_and_dappo_tunes_it(lh2, tmp_path, monkeypatch):
    from mlflow.tracking import MlflowClient

    from assets_defs.training import _dagger_metadata
    from maptca.policy.ensemble import TCAEnsemble
    from maptca.tracking import Tracker
    from maptca.train import bc_stage, stages
    from maptca.train.dagger import DAggerConfig
    from maptca.train.dappo import DAPPOConfig, train_dappo
    from maptca.train.push_expert import push_routes

    with pytest.raises(ValueError, match="val_push_expert needs val_top"):
        DAggerConfig(val_push_expert=True)
    # tiny policies validate alike: the routed ensemble's real score is lifted here so that the stage keeps it
    real, scored = bc_stage.validate_push_expert, []

    def lifted(*args, **kwargs):
        routed, score = real(*args, **kwargs)
        scored.append(score)
        return routed, score + 1.0

    monkeypatch.setattr(bc_stage, "validate_push_expert", lifted)
    dagger = DAggerConfig(rounds=1, episodes=1, num_envs=1, val_episodes=1, val_top=2, val_more_episodes=1,
                          val_push_expert=True)
    tracker = Tracker(tmp_path / "mlflow", "maptca/lh2")

    def stage():
        return bc_stage.run_bc_stage(lh2.data, SIZES, BCConfig(epochs=2, batch_size=128, threads=1), 0.5,
                                     tmp_path / "bc", tmp_path / "work", tracker, {},
                                     stages.CheckpointEval(1, 10_000, num_envs=1), lh2.embedder, dagger=dagger)

    summary = stage()
    again = summary["dagger_revalidated"]
    best = min(again, key=lambda n: (-again[n], summary["dagger_candidates"].index(n)))
    name = f"{best} + push expert"
    assert summary["dagger_kept"] == name and summary["dagger_push_expert"] == {"name": name,
                                                                                "val_pa_success": scored[0] + 1.0}
    assert sum(1 for row in summary["history"] if row.get("push_expert")) == 2   # its BC's two epochs
    saved, _ = load_policy(tmp_path / "bc" / stages.POLICY_FILE)
    assert isinstance(saved, TCAEnsemble) and saved.combine == "by_step"
    assert [c.push_hands for c in saved.member_configs] == [False, True]
    assert saved.routes.tolist() == push_routes(lh2.data.pa_steps, saved.config.max_plan_steps)[0]
    spec = lh2.spec.with_va(saved.config)
    assert spec.push_hands
    ev = stages.CheckpointEval(1, 10_000, num_envs=1).run(saved, spec)
    assert summary["eval"]["average_pa_success"] == ev.average_pa_success()   # the check ran it with the hands
    run = MlflowClient(tracking_uri=tracker.uri).get_run(summary["mlflow_run_id"])
    assert run.data.metrics["dagger/val_push_expert_average_pa_success"] == pytest.approx(scored[0] + 1.0)
    assert _dagger_metadata(summary)["dagger_push_expert"].data == {name: round(scored[0] + 1.0, 3)}
    # run again: every training, the expert's included, is read back from its finished state, the same file
    assert stage()["dagger_kept"] == name and len(scored) == 2 and scored[1] == scored[0]
    again_saved, _ = load_policy(tmp_path / "bc" / stages.POLICY_FILE)
    for k, v in saved.state_dict().items():
        assert torch.equal(v, again_saved.state_dict()[k]), k
    # DA-PPO fine-tunes both members: the demos' push frames reach the expert through the demo loss
    tuned = copy.deepcopy(saved)
    before = {k: v.clone() for k, v in tuned.state_dict().items()}
    cfg = DAPPOConfig(iterations=1, num_envs=2, num_workers=1, rollout_steps=24, minibatch_size=24,
                      update_epochs=2, demo_batch=64, critic_warmup=0, threads=1)
    train_dappo(tuned, spec, lh2.hand_samples, cfg, tmp_path / "ppo.pt", "routed")
    changed = {k for k, v in tuned.state_dict().items() if not torch.equal(v, before[k])}
    for i in ("0", "1"):
        assert any(k.startswith(f"members.{i}.head.") for k in changed), (i, sorted(changed))
    assert np.isfinite([v.float().sum().item() for v in tuned.state_dict().values()]).all()


def test_the_push_expert_is_only_offered_on_a_plan_with_a_push(task_data, tmp_path):
    from maptca.tracking import Tracker
    from maptca.train import bc_stage, stages
    from maptca.train.dagger import DAggerConfig

    lh1 = task_data("lh1", SIZES)
    dagger = DAggerConfig(rounds=1, episodes=1, num_envs=1, val_episodes=1, val_top=2, val_more_episodes=1,
                          val_push_expert=True)
    summary = bc_stage.run_bc_stage(lh1.data, SIZES, BCConfig(epochs=1, batch_size=128, threads=1), 0.5,
                                    tmp_path / "bc", tmp_path / "work", Tracker(tmp_path / "mlflow", "maptca/lh1"),
                                    {}, stages.CheckpointEval(1, 10_000, num_envs=1), lh1.embedder, dagger=dagger)
    assert summary["dagger_push_expert"] == {} and "push expert" not in summary["dagger_kept"]
    assert not (tmp_path / "work" / "push_expert").exists()
    assert dataclasses.replace(dagger, val_push_expert=False).training_fields() == dagger.training_fields()
