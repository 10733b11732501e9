"""The smoke graph through run_main against one Dagster instance: incremental reruns, config changes, a kill."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient
from dagster import AssetCheckKey, AssetKey, AssetSelection, DagsterInstance, materialize

from assets_defs import Storage
from assets_defs.pa_dataset import _content_hash
from assets_defs.training import dappo_checkpoint, dappo_checkpoint_loads
from maptca.data.dpa import read_dpa_meta
from maptca.data.integrity import check_dpa
from maptca.data.sessions import covered_pairs
from maptca.tracking import Tracker
from pipelines import run_main

REPO = Path(__file__).resolve().parents[1]


def _check_evaluation(instance: DagsterInstance, asset: str = "pa_dataset", check: str = "pa_dataset_integrity"):
    (record,) = instance.event_log_storage.get_asset_check_execution_history(AssetCheckKey(AssetKey(asset), check),
                                                                           limit=1)
    return record.event.dagster_event.event_specific_data


def _check_passed(instance: DagsterInstance, asset: str = "pa_dataset", check: str = "pa_dataset_integrity") -> bool:
    return bool(_check_evaluation(instance, asset, check).passed)


def _kill_when(env: dict, args: list[str], started, what: str, timeout: float = 240) -> None:
    """Starts run_main in a subprocess and SIGKILLs it (and its pools) as soon as `started()` is true."""
    proc = subprocess.Popen([sys.executable, "-m", "pipelines.run_main", *args], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            assert proc.poll() is None, f"run_main finished before it could be interrupted during {what}"
            if started():
                break
            time.sleep(0.1)
        else:
            raise AssertionError(f"{what} never started")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)


def _kill_during_dataset_write(env: dict, args: list[str], datasets: Path) -> None:
    """Kills run_main once lerobot has written episodes into the dataset's temp folder."""
    _kill_when(env, args, lambda: bool(list((datasets / "maptca").glob(".dpa.tmp-*/ds/data/**/*.parquet"))),
               "the dataset write")


def _sorted(done: dict[str, list[str]]) -> dict[str, list[str]]:
    return {k: sorted(v) for k, v in done.items()}


@pytest.mark.timeout(1500)   # the whole smoke graph several times over, and four killed runs
def test_smoke_graph_incremental_and_interrupted(tmp_path, monkeypatch):
    home, out, datasets = tmp_path / "home", tmp_path / "out", tmp_path / "datasets"
    monkeypatch.setenv("DAGSTER_HOME", str(home))
    kw = {"output_root": str(out), "datasets_root": str(datasets)}
    root = datasets / "maptca" / "dpa"

    first = _sorted(run_main.run("smoke", ["lh1"], **kw))
    # the partitioned stage after the DPA: the plan, its reward, the LH demos, the policy trained on them and
    # its evaluation (with Table II after it); the baselines, which never read the DPA, train on lh1 too
    downstream = ["bc_checkpoint", "dappo_checkpoint", "eval_report", "lh_demo", "lh_plan", "r_llm"]
    baselines = ["damat_checkpoint", "lh_teleop_dataset", "tca_checkpoint"]
    assert first == {"lh1": sorted(["scene", *downstream, *baselines]), "-": ["d_rag", "pa_dataset", "table_ii"]}
    assert (out / "bc_checkpoint" / "lh1" / "policy.pt").exists()
    assert (out / "dappo_checkpoint" / "lh1" / "policy.pt").exists()
    instance = DagsterInstance.get()
    assert _check_passed(instance)
    episodes_1, hash_1 = read_dpa_meta(root)[0]["summary"]["total_episodes"], _content_hash(root)

    # Table II with the three methods, their recordings, one MLflow evaluation run per method
    table = json.loads((out / "table_ii" / "table_ii.json").read_text())
    assert list(table["partitions"]) == ["lh1"]
    assert list(table["partitions"]["lh1"]["cells"]) == ["DA-MAT", "TCA", "MAP-TCA"]
    assert all(c["n"] == 2 for cells in table["partitions"]["lh1"]["cells"].values() for c in cells)
    assert sorted(f.name for f in (out / "eval_report" / "lh1" / "recordings").glob("*.rrd")) == [
        "da-mat.rrd", "map-tca.rrd", "tca.rrd"]
    tracker = Tracker(out / "mlflow", "maptca/lh1")
    client = MlflowClient(tracker.uri)
    runs = client.search_runs([client.get_experiment_by_name("maptca/lh1").experiment_id], "tags.kind = 'evaluation'")
    assert sorted(r.data.tags["method"] for r in runs) == ["DA-MAT", "MAP-TCA", "TCA"]
    assert all("eval/table_average" in r.data.metrics for r in runs)

    # nothing changed: nothing recomputed
    assert run_main.run("smoke", ["lh1"], **kw) == {"lh1": [], "-": []}
    # another variant's scene (which the DPA does not read), then lh1's scene and plan recomputed to the same
    # bytes: their content hashes are unchanged, so nothing below them is recomputed
    assert run_main.run("smoke", ["lh2"], only=["scene"], **kw) == {"lh2": ["scene"], "-": []}
    assert _sorted(run_main.run("smoke", ["lh1"], only=["scene", "lh_plan"], force=True, **kw)) == {
        "lh1": ["lh_plan", "scene"], "-": []}
    assert run_main.run("smoke", ["lh1"], **kw) == {"lh1": [], "-": []}
    # only the evaluation episode count changed: only the evaluation reruns
    assert _sorted(run_main.run("smoke", ["lh1"], overrides=["eval_report.episodes=1"], **kw)) == {
        "lh1": ["eval_report"], "-": ["table_ii"]}

    # a run that would grow the dataset, killed while lerobot writes it: the previous dataset is intact
    env = {**os.environ, "DAGSTER_HOME": str(home)}
    args = ["--preset", "smoke", "--partitions", "lh1", "--set", "pa_dataset.rounds=2",
            "--output-root", str(out), "--datasets-root", str(datasets)]
    _kill_during_dataset_write(env, args, datasets)
    assert _content_hash(root) == hash_1
    assert check_dpa(root, covered_pairs()) == []
    assert list((datasets / "maptca").glob(".dpa.tmp-*")), "the killed write left its temp folder (expected)"

    # only the episode count changed: pa_dataset and what depends on it (down to both policy checkpoints) are
    # recomputed, the scene is not; the killed write's temp folder is cleared
    third = _sorted(run_main.run("smoke", ["lh1"], overrides=["pa_dataset.rounds=2"], **kw))
    assert third == {"lh1": downstream, "-": ["d_rag", "pa_dataset", "table_ii"]}
    assert not list((datasets / "maptca").glob(".dpa.*"))
    meta, _ = read_dpa_meta(root)
    assert meta["config"]["rounds"] == 2 and meta["summary"]["total_episodes"] > episodes_1
    assert _check_passed(instance)
    assert run_main.run("smoke", ["lh1"], overrides=["pa_dataset.rounds=2"], **kw) == {"lh1": [], "-": []}
    # the worker count is config, not data: pa_dataset re-records (there and back) to the same content hash, and
    # nothing below it is recomputed
    hash_2 = _content_hash(root)
    assert run_main.run("smoke", ["lh1"], overrides=["pa_dataset.rounds=2", "pa_dataset.workers=0"], **kw) == {
        "lh1": [], "-": ["pa_dataset"]}
    assert run_main.run("smoke", ["lh1"], overrides=["pa_dataset.rounds=2"], **kw) == {"lh1": [], "-": ["pa_dataset"]}
    assert _content_hash(root) == hash_2

    # a planner server that is down: the run fails naming it, and the last good plan stays as it was
    plan_file = out / "planner" / "lh1" / "plan.json"
    before = plan_file.read_bytes()
    with pytest.raises(Exception, match="127.0.0.1:9"):
        run_main.run("smoke", ["lh1"], overrides=["pa_dataset.rounds=2", "lh_plan.backend=openai",
                                                   "lh_plan.base_url=http://127.0.0.1:9", "lh_plan.http_retries=0",
                                                   "lh_plan.timeout_s=2"], **kw)
    assert plan_file.read_bytes() == before
    assert not list(plan_file.parent.parent.glob(".lh1.*")), "no half-written plan folder"


    # a reworded request (the planner's prompt): the plan is recomputed; the composer plans the same steps for it,
    # so the plan's content hash is unchanged and nothing below it is retrained (the DPA and D_RAG, upstream,
    # stay as they are too)
    reply_before = json.loads(plan_file.read_text())["reply"]
    base = ["pa_dataset.rounds=2", "lh_plan.request=Put both fruits into the bowl."]
    assert run_main.run("smoke", ["lh1"], overrides=base, **kw) == {"lh1": ["lh_plan"], "-": []}
    plan = json.loads(plan_file.read_text())
    assert plan["request"] == "Put both fruits into the bowl." and plan["reply"] == reply_before
    cli = ["--preset", "smoke", "--partitions", "lh1", "--output-root", str(out), "--datasets-root", str(datasets)]
    sets = [x for o in base for x in ("--set", o)]

    # killed during training: the last checkpoint folder is untouched, and the next run resumes the training
    state, policy = out / "work" / "bc_checkpoint" / "lh1" / "training_state.pt", out / "bc_checkpoint" / "lh1" / "policy.pt"
    before, t_kill = policy.read_bytes(), time.time()
    _kill_when(env, cli + sets + ["--set", "bc_checkpoint.epochs=400"],
               lambda: state.exists() and state.stat().st_mtime > t_kill, "BC training")
    assert policy.read_bytes() == before
    killed_run = (state.parent / "mlflow_run_id").read_text().split()[1]
    resumed = _sorted(run_main.run("smoke", ["lh1"], overrides=base + ["bc_checkpoint.epochs=400"], **kw))
    assert resumed == {"lh1": ["bc_checkpoint", "dappo_checkpoint", "eval_report"], "-": ["table_ii"]}
    metrics = json.loads((policy.parent / "metrics.json").read_text())
    assert metrics["resumed_from_epoch"] >= 1 and len(metrics["history"]) == 400
    assert metrics["mlflow_run_id"] == killed_run   # the same MLflow run, continued
    # the library's own log line about it is in the run's structured event log (dagster.yaml's managed loggers)
    bc_run = instance.get_latest_materialization_event(AssetKey("bc_checkpoint")).run_id
    assert any((e.user_message or "").startswith("BC resumes after epoch") for e in instance.all_logs(bc_run))
    base.append("bc_checkpoint.epochs=400")
    sets += ["--set", "bc_checkpoint.epochs=400"]

    # killed during evaluation: the last report is untouched; the next run redoes only the evaluation
    report = out / "eval_report" / "lh1" / "report.json"
    before = report.read_bytes()
    _kill_when(env, cli + sets + ["--set", "eval_report.episodes=3"],
               lambda: bool(list(report.parent.parent.glob(".lh1.tmp-*"))), "the evaluation")
    assert report.read_bytes() == before
    assert _sorted(run_main.run("smoke", ["lh1"], overrides=base + ["eval_report.episodes=3"], **kw)) == {
        "lh1": ["eval_report"], "-": ["table_ii"]}
    assert json.loads(report.read_text())["methods"]["MAP-TCA"]["episodes"] == 3
    assert not list(report.parent.parent.glob(".lh1.*")), "the killed evaluation's temp folder was cleared"

    # a truncated policy checkpoint on disk: its check fails naming the file, and the evaluation will not use it
    for asset, check in (("dappo_checkpoint", "dappo_checkpoint_loads"), ("tca_checkpoint", "tca_checkpoint_loads"),
                         ("lh_teleop_dataset", "lh_teleop_dataset_sound")):
        assert _check_passed(instance, asset, check), check
    policy_file = out / "dappo_checkpoint" / "lh1" / "policy.pt"
    policy_file.write_bytes(policy_file.read_bytes()[:1000])
    storage = Storage(root=str(out), datasets_root=str(datasets))
    # the check alone, as from the UI's "execute checks": it looks at every materialized partition (lh1 here)
    materialize([dappo_checkpoint, dappo_checkpoint_loads], instance=instance, resources={"storage": storage},
                selection=AssetSelection.checks(dappo_checkpoint_loads), raise_on_error=False)
    evaluation = _check_evaluation(instance, "dappo_checkpoint", "dappo_checkpoint_loads")
    assert not evaluation.passed and "truncated" in str(evaluation.metadata["problems"].value)
    assert str(policy_file) in str(evaluation.metadata["problems"].value)
    with pytest.raises(Exception, match="corrupted or truncated"):
        run_main.run("smoke", ["lh1"], overrides=base + ["eval_report.episodes=1"], **kw)
