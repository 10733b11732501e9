"""Thin Dagster assets over the ``maptca`` library: assets, asset checks, resources, partitions, presets.

Imports go one way: ``pipelines -> assets_defs -> maptca``; nothing in ``maptca`` imports Dagster.
"""

from __future__ import annotations

from assets_defs.partitions import variant_partitions
from assets_defs.resources import Storage
from assets_defs.scene import scene

ALL_ASSETS = [scene]

__all__ = ["ALL_ASSETS", "Storage", "scene", "variant_partitions"]
