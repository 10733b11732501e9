"""The Dagster code location: every asset, its resources and the main job (``dagster dev -m pipelines.definitions``)."""

from __future__ import annotations

from dagster import AssetSelection, Definitions, define_asset_job

from assets_defs import ALL_ASSETS, ALL_CHECKS, Storage

main_job = define_asset_job(
    "main_job",
    selection=AssetSelection.all(),
    description="Every asset; partitioned assets run one scene variant (partition) per run.",
)

defs = Definitions(assets=ALL_ASSETS, asset_checks=ALL_CHECKS, resources={"storage": Storage()}, jobs=[main_job])
