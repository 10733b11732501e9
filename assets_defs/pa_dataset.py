"""The ``pa_dataset`` asset (the paper's DPA, as a LeRobot v3.0 dataset) and its blocking integrity check."""

# No `from __future__ import annotations` here: Dagster checks the `context` annotation at definition time.
import hashlib
from pathlib import Path

from dagster import (AssetCheckExecutionContext, AssetCheckResult, AssetCheckSeverity, AssetExecutionContext, Config,
                     DataVersion, MaterializeResult, MetadataValue, asset, asset_check)
from pydantic import Field

from assets_defs.code_version import code_version_of
from assets_defs.lineage import latest_path
from assets_defs.resources import Storage
from maptca.data.collect import collect_demos, recording_jobs
from maptca.data.dpa import DPASummary, write_dpa
from maptca.data.integrity import check_dpa
from maptca.data.recorder import CameraConfig
from maptca.data.sessions import covered_pairs
from maptca.sim.robot import ARMS
from maptca.sim.tasks import PRIMITIVE_ACTIONS
from maptca.viz.rerun_dpa import write_dpa_recording

PA_DATASET_CODE_VERSION = code_version_of(
    "maptca.data.collect", "maptca.data.dpa", "maptca.data.features", "maptca.data.pa_specs", "maptca.data.recorder",
    "maptca.data.sessions", "maptca.viz.rerun_dpa", "maptca.teleop.scripted", "maptca.teleop.grasp",
    "maptca.sim.env", "maptca.sim.predicates", "maptca.sim.task_space", "maptca.sim.ik", "maptca.sim.plans",
    "maptca.sim.scene", "maptca.sim.objects", "maptca.sim.targets", "maptca.sim.geometry", "maptca.sim.handles",
    "maptca.sim.robot", "maptca.io_utils", extra_files=["robot_models/*.xml"])
RRD_NAME = "demos.rrd"
# settings that do not change the recorded demos (the worker count) or only the rerun view beside them: kept out
# of the dataset's stored config, so changing them re-records to the same content hash and retrains nothing
NOT_IN_DATA = {"workers", "rrd_episodes_per_pa"}


class PADatasetConfig(Config):
    """How much to record. Every round runs each recording session of `maptca.data.sessions` once."""

    rounds: int = Field(default=2, ge=1, description="recording rounds; each (PA, arm) gets >= this many attempts")
    seed: int = Field(default=0, description="seed of the first session; each session gets its own")
    workers: int = Field(default=2, ge=0, description="simulation processes (0: the run process itself)")
    repo_id: str = Field(default="maptca/dpa", min_length=1, description="dataset label and folder under datasets_root")
    camera: bool = Field(default=False, description="store a rendered camera stream (observation.images.front)")
    camera_width: int = Field(default=128, ge=16)
    camera_height: int = Field(default=96, ge=16)
    rrd_episodes_per_pa: int = Field(default=2, ge=1, description="episodes per PA in the rerun recording")


@asset(code_version=PA_DATASET_CODE_VERSION, group_name="data", kinds={"lerobot"})
def pa_dataset(context: AssetExecutionContext, config: PADatasetConfig, storage: Storage) -> MaterializeResult:
    """Primitive-action demonstrations (DPA) of every PA and arm on seen objects, as a LeRobot v3.0 dataset."""
    root = storage.dataset_path(config.repo_id)
    camera = CameraConfig(config.camera_width, config.camera_height) if config.camera else None
    jobs = recording_jobs(config.rounds, config.seed)
    context.log.info(f"recording {len(jobs)} sessions ({config.rounds} rounds) on {config.workers} workers -> {root}")
    summary = write_dpa(
        collect_demos(jobs, workers=config.workers, camera=camera), root, config.repo_id, fps=25,
        image_shape=None if camera is None else (camera.height, camera.width, 3),
        config=config.model_dump(exclude=NOT_IN_DATA))
    rrd = write_dpa_recording(root, root / "viz" / RRD_NAME, per_pa=config.rrd_episodes_per_pa)
    return MaterializeResult(
        data_version=DataVersion(_content_hash(root)),
        metadata={
            "path": MetadataValue.path(str(root)),
            "repo_id": config.repo_id,
            "episodes": summary.total_episodes,
            "frames": summary.total_frames,
            "failed_demos": summary.total_failures,
            "success_rate": round(summary.total_episodes / max(1, summary.total_episodes + summary.total_failures), 4),
            "per_pa_arm": MetadataValue.md(_counts_table(summary)),
            "rerun_recording": MetadataValue.path(rrd["path"]),
            "load_with": MetadataValue.md(f"`LeRobotDataset({config.repo_id!r}, root={str(root)!r})`"),
        },
    )


@asset_check(asset=pa_dataset, blocking=True, description="loads with lerobot; every PA and both arms; no NaN; "
             "stats match the data; episodes end done on a rewarded step")
def pa_dataset_integrity(context: AssetCheckExecutionContext, storage: Storage) -> AssetCheckResult:
    try:
        path = latest_path(context, pa_dataset.key)
    except FileNotFoundError as e:
        return AssetCheckResult(passed=False, severity=AssetCheckSeverity.ERROR, metadata={"problems": str(e)})
    problems = check_dpa(path, covered_pairs())
    return AssetCheckResult(passed=not problems, severity=AssetCheckSeverity.ERROR,
                            metadata={"path": MetadataValue.path(str(path)), "problem_count": len(problems),
                                      "problems": MetadataValue.md("\n".join(f"- {p}" for p in problems) or "none")})


def _counts_table(s: DPASummary) -> str:
    rows = ["| PA | arm | episodes | frames | failed |", "|---|---|---|---|---|"]
    for pa in PRIMITIVE_ACTIONS:
        for arm in ARMS:
            n = s.episodes.get(pa, {}).get(arm, 0)
            f = s.frames.get(pa, {}).get(arm, 0)
            x = s.failures.get(pa, {}).get(arm, 0)
            if n or x:
                rows.append(f"| {pa} | {arm} | {n} | {f} | {x} |")
    return "\n".join(rows)


def _content_hash(root: Path) -> str:
    """sha256 over the dataset's data and metadata files (names and bytes), 16 hex digits."""
    digest = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and "viz" not in p.relative_to(root).parts:
            digest.update(p.relative_to(root).as_posix().encode() + b"\0" + p.read_bytes())
    return digest.hexdigest()[:16]
