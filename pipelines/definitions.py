"""The Dagster code location: every asset, its resources, the jobs and the schedule (``dagster dev -m pipelines.definitions``)."""

from __future__ import annotations

from dagster import AssetSelection, Definitions, define_asset_job

from assets_defs import ALL_ASSETS, ALL_CHECKS, JOBS, SCHEDULES, Storage
from assets_defs.partitions import task_partitions
from pipelines.executors import executor_from_env

# A Dagster job has one partitions definition, so the graph is two jobs: the baselines' assets are partitioned
# by seen LH task (lh1..lh4), everything else by scene variant (or not at all). `make run` runs both.
baseline_keys = [k for a in ALL_ASSETS if a.partitions_def == task_partitions for k in a.keys]
main_job = define_asset_job(
    "main_job",
    selection=AssetSelection.all() - AssetSelection.assets(*baseline_keys),
    description="Every asset but the baselines' training; partitioned assets run one scene variant per run.",
)
baselines_job = define_asset_job(
    "baselines_job",
    selection=AssetSelection.assets(*baseline_keys),
    description="The baselines: LH teleop demos, TCA and DA-MAT, one seen LH task (lh1..lh4) per run.",
)

defs = Definitions(assets=ALL_ASSETS, asset_checks=ALL_CHECKS, resources={"storage": Storage()},
                   jobs=[main_job, baselines_job, *JOBS], schedules=SCHEDULES,
                   executor=executor_from_env())   # a deployment setting: MAPTCA_EXECUTOR (pipelines/executors.py)
