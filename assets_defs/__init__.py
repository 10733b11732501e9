"""Thin Dagster assets over the ``maptca`` library: assets, asset checks, resources, partitions, presets.

Imports go one way: ``pipelines -> assets_defs -> maptca``; nothing in ``maptca`` imports Dagster.
"""

from __future__ import annotations

from assets_defs.pa_dataset import pa_dataset, pa_dataset_integrity
from assets_defs.partitions import variant_partitions
from assets_defs.resources import Storage
from assets_defs.scene import scene

ALL_ASSETS = [scene, pa_dataset]
ALL_CHECKS = [pa_dataset_integrity]

__all__ = ["ALL_ASSETS", "ALL_CHECKS", "Storage", "pa_dataset", "pa_dataset_integrity", "scene", "variant_partitions"]
