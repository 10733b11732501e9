"""Evaluation: ``eval_report`` (per scene variant, the three methods on one shared seed set, each an MLflow
run) and ``table_ii`` (the paper's Table II assembled from every variant's report), plus the daily
re-evaluation schedule that reruns ``eval_report`` on a fresh seed set (``table_ii`` follows it)."""

# No `from __future__ import annotations` here: Dagster checks the `context` annotation at definition time.
import base64
import datetime as dt
import json
import os
import re
import shutil
from pathlib import Path

from dagster import (AssetDep, AssetExecutionContext, AssetSelection, AutomationCondition, Config, DefaultScheduleStatus,
                     MaterializeResult, MetadataValue, RunRequest, ScheduleEvaluationContext, asset, define_asset_job,
                     schedule)
from pydantic import Field, field_validator

from assets_defs.baselines import damat_checkpoint, final_policy, tca_checkpoint
from assets_defs.code_version import code_version_of
from assets_defs.partitions import seen_task, task_to_variants, variant_partitions
from assets_defs.planner import _load_reply, lh_plan
from assets_defs.resources import Storage
from assets_defs.training import EVAL_SEED, _device, dappo_checkpoint
from maptca.sim.tasks import variant

EVAL_CODE_VERSION = code_version_of("maptca.eval.compare", "maptca.eval.report", "maptca.eval.rollout",
                                    "maptca.viz.rerun_eval", "maptca.viz.plots", "maptca.policy.runtime",
                                    "maptca.baselines.handwritten", "maptca.train.stages")
TABLE_CODE_VERSION = code_version_of("maptca.eval.report", "maptca.viz.plots")
REPORT_FILE, TABLE_MD, TABLE_JSON = "report.json", "table_ii.md", "table_ii.json"
DEFAULT_SEED = EVAL_SEED   # the checkpoints' checks run on these seeds too (see EVAL_SEED)


class EvalReportConfig(Config):
    """How many episodes, on which seeds, how parallel, and how many of them to record."""

    episodes: int = Field(default=25, ge=1, description="episodes per method (the paper: 25)")
    seed: int = Field(default=DEFAULT_SEED, ge=0, description="first seed of the shared seed set")
    num_envs: int = Field(default=8, ge=1, description="episodes run at once")
    num_workers: int = Field(default=-1, ge=-1, description="env processes, this one included (0: all in this "
                             "one; -1: one per core of this machine)")
    record_episodes: int = Field(default=3, ge=0, description="episodes per method in the rerun recording")
    device: str = "cpu"

    @field_validator("device")
    @classmethod
    def _check_device(cls, v: str) -> str:
        return _device(v)


def _checkpoints(storage: Storage, partition: str):
    """The three methods' checkpoints for a variant, with how each was trained."""
    from maptca.baselines.handwritten import hand_written_reply
    from maptca.eval.compare import MethodCheckpoint
    from maptca.train.stages import POLICY_FILE

    task = seen_task(partition)
    teleop = (f"BC + DA-PPO on the LH teleop demos of {task} (seen objects) with the hand-written reward; "
              "not retrained for this variant (no planner)")
    return [
        MethodCheckpoint("DA-MAT", final_policy(storage, "damat_checkpoint", task),
                         hand_written_reply(task), teleop + "; observations only"),
        MethodCheckpoint("TCA", final_policy(storage, "tca_checkpoint", task),
                         hand_written_reply(task), teleop + "; the reference plan as context"),
        MethodCheckpoint("MAP-TCA", storage.path("dappo_checkpoint", partition, POLICY_FILE),
                         _load_reply(str(storage.path("planner", partition))),
                         f"BC + DA-PPO on LH_demo and R_LLM that MAP synthesised for {partition} (its own objects)"),
    ]


def _metric(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_\-./ :]", "", name).strip().replace(" ", "_").lower()


def _png_md(path: Path) -> str:
    return f"![{path.stem}](data:image/png;base64,{base64.b64encode(path.read_bytes()).decode()})"


@asset(partitions_def=variant_partitions, code_version=EVAL_CODE_VERSION, group_name="evaluation",
       kinds={"mlflow", "rerun"},
       deps=[dappo_checkpoint, lh_plan, AssetDep(tca_checkpoint, partition_mapping=task_to_variants),
             AssetDep(damat_checkpoint, partition_mapping=task_to_variants)])
def eval_report(context: AssetExecutionContext, config: EvalReportConfig, storage: Storage) -> MaterializeResult:
    """DA-MAT, TCA and MAP-TCA on one scene variant: the same seeds and randomisation for all; success of every
    PA per arm by the env's predicates, Table II's columns with 95 % Wilson intervals, rerun recordings."""
    from maptca.eval.compare import evaluate_method, load_checkpoints
    from maptca.eval.report import METHODS, PAPER_N, PAPER_TABLE, table_ii, table_markdown
    from maptca.eval.rollout import eval_seeds
    from maptca.viz.plots import plot_success_bars
    from maptca.viz.rerun_eval import write_eval_recording

    partition = context.partition_key
    task, objects = variant(partition)
    seeds = eval_seeds(config.episodes, config.seed)
    checkpoints = _checkpoints(storage, partition)
    missing = [str(c.policy_file) for c in checkpoints if not c.policy_file.exists()]
    if missing:
        raise FileNotFoundError(f"eval_report {partition}: checkpoints missing (materialize them first): {missing}")
    loaded = load_checkpoints(checkpoints, config.device)   # a bad file fails here, before any episode
    tracker = storage.tracker(partition)
    workers = config.num_workers if config.num_workers >= 0 else min(os.cpu_count() or 1, config.num_envs)
    reports, recordings = {}, {}
    with storage.atomic_dir("eval_report", partition) as tmp:
        for ck, (policy, meta) in zip(checkpoints, loaded):
            context.log.info(f"evaluating {ck.method} on {partition}: {len(seeds)} episodes")
            report, _, traces = evaluate_method(ck, policy, meta, partition, task, objects, seeds, config.num_envs,
                                                workers, config.record_episodes, cache_dir=storage.path("eval_cache"))
            if traces:
                rec = write_eval_recording([(f"{ck.method} {partition}", t) for t in traces],
                                           tmp / "recordings" / f"{_metric(ck.method)}.rrd")
                recordings[ck.method] = {**rec, "path": str(storage.path("eval_report", partition, "recordings",
                                                                        Path(rec["path"]).name))}
            tags = {"dagster_run_id": context.run.run_id, "asset": "eval_report", "partition": partition,
                    "method": ck.method, "kind": "evaluation", "code_version": EVAL_CODE_VERSION}
            params = {"episodes": len(seeds), "first_seed": seeds[0], "checkpoint": str(ck.policy_file),
                      "trained_on": ck.trained_on, "horizon": report["horizon"]}
            with tracker.run(f"eval_report/{partition}/{ck.method}", tags, params) as run:
                run({"eval/table_average": report["table_average"], "eval/average_pa_success": report["average_pa_success"],
                     "eval/task_success": report["task_success"],
                     "eval/sim_unstable_episodes": report["sim_unstable_episodes"],
                     **{f"eval/col/{_metric(k)}": v["rate"] for k, v in report["columns"].items()},
                     **{f"eval/pa/{_metric(k)}": v["rate"] for k, v in report["steps"].items()}}, 0)
                report["mlflow_run_id"] = run.run_id
            reports[ck.method] = report
        table = table_ii({partition: reports})
        cells = table["partitions"][partition]["cells"]
        paper = {m: [None if x is None else x / PAPER_N for x in v] for m, v in PAPER_TABLE.get(partition, {}).items()}
        plot_success_bars(table["partitions"][partition]["columns"], cells, tmp / "bars.png", f"Table II, {partition}",
                          paper)
        summary = {"partition": partition, "task": task, "objects": list(objects), "seeds": seeds,
                   "methods": reports, "recordings": recordings}
        md = table_markdown(table)
        (tmp / REPORT_FILE).write_text(json.dumps(summary, indent=1))
        (tmp / "report.md").write_text(md)
    out = storage.path("eval_report", partition)
    return MaterializeResult(metadata={
        "path": MetadataValue.path(str(out)),
        "table": MetadataValue.md(md + "\n\n" + "\n".join(f"- {m}: {reports[m]['trained_on']}" for m in METHODS)),
        "bars": MetadataValue.md(_png_md(out / "bars.png")),
        **{f"average/{m}": round(reports[m]["table_average"], 3) for m in METHODS},
        **{f"sim_unstable_episodes/{m}": reports[m]["sim_unstable_episodes"] for m in METHODS},
        "episodes": len(seeds), "first_seed": seeds[0],
        "recordings": MetadataValue.json({m: r["path"] for m, r in recordings.items()}),
    })


@asset(code_version=TABLE_CODE_VERSION, group_name="evaluation", kinds={"mlflow"}, deps=[eval_report],
       automation_condition=AutomationCondition.eager())
def table_ii(context: AssetExecutionContext, storage: Storage) -> MaterializeResult:
    """The paper's Table II from every variant's eval_report: per task the PAs the paper reports, X/N per method,
    the averages over LH#1-4 and over the unseen objects next to the paper's; markdown, JSON, bar charts, MLflow."""
    from maptca.eval.report import table_ii as assemble, table_markdown

    reports, first_seeds = {}, {}
    for partition in variant_partitions.get_partition_keys():
        f = storage.path("eval_report", partition, REPORT_FILE)
        if f.exists():
            data = json.loads(f.read_text())
            reports[partition] = data["methods"]
            first_seeds[partition] = data["seeds"][0]
    if not reports:
        raise FileNotFoundError("table_ii: no eval_report on disk yet (materialize eval_report first)")
    table = assemble(reports)
    md = table_markdown(table)
    with storage.atomic_dir("table_ii") as tmp:
        (tmp / TABLE_MD).write_text(md)
        (tmp / TABLE_JSON).write_text(json.dumps({**table, "first_seeds": first_seeds}, indent=1))
        for p in table["partitions"]:   # each report's own chart (the same cells): copied, not drawn again
            shutil.copyfile(storage.path("eval_report", p, "bars.png"), tmp / f"bars_{p}.png")
    out = storage.path("table_ii")
    tracker = storage.tracker("table_ii")
    with tracker.run("table_ii", {"dagster_run_id": context.run.run_id, "asset": "table_ii", "kind": "evaluation",
                                  "code_version": TABLE_CODE_VERSION}, {"partitions": ",".join(reports)}) as run:
        for group, a in table["averages"].items():
            run({f"{_metric(group)}/{_metric(m)}": v for m, v in a["ours"].items()}, 0)
        for f in sorted(out.iterdir()):
            run.log_artifact(f, "table_ii")
    images = "\n\n".join(_png_md(out / f"bars_{p}.png") for p in table["partitions"])
    return MaterializeResult(metadata={
        "path": MetadataValue.path(str(out)), "table": MetadataValue.md(md), "bars": MetadataValue.md(images),
        "averages": MetadataValue.json(table["averages"]), "partitions": list(reports),
    })


EVALUATION_ASSETS = AssetSelection.assets(eval_report, table_ii)
reevaluation_job = define_asset_job(
    "reevaluation_job", selection=AssetSelection.assets(eval_report),
    description="Re-evaluates the latest checkpoints (eval_report per variant; table_ii follows on its "
                "automation condition). Trains nothing.")


def fresh_seed(day: dt.date) -> int:
    """The first seed of a scheduled re-evaluation: a new 1000-seed block per day, apart from the defaults."""
    return 1_000_000 + (day - dt.date(2026, 1, 1)).days * 1000


@schedule(job=reevaluation_job, cron_schedule="0 3 * * *", default_status=DefaultScheduleStatus.RUNNING,
          description="Daily at 03:00: every variant's eval_report on a fresh seed set (a new MLflow run each).")
def daily_reevaluation(context: ScheduleEvaluationContext):
    day = (context.scheduled_execution_time or dt.datetime.now(dt.timezone.utc)).date()
    seed = fresh_seed(day)
    for partition in variant_partitions.get_partition_keys():
        yield RunRequest(run_key=f"reeval-{day.isoformat()}-{partition}", partition_key=partition,
                         run_config={"ops": {"eval_report": {"config": {"seed": seed}}}},
                         tags={"maptca/reevaluation": day.isoformat()})
