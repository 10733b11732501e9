"""The scene-variant partitions: each LH task with its seen objects, and LH#1/LH#2 with unseen objects."""

from __future__ import annotations

from dagster import StaticPartitionsDefinition

from maptca.sim.tasks import VARIANTS

# lh1, lh2, lh3, lh4, lh1_unseen, lh2_unseen (the keys of maptca.sim.tasks.VARIANTS, in that order).
variant_partitions = StaticPartitionsDefinition(list(VARIANTS))
