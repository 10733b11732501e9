"""The partitions: scene variants (each LH task with its seen objects, and LH#1/LH#2 with unseen objects), and
the seen LH tasks alone (what the baselines are trained on)."""

from __future__ import annotations

from dagster import StaticPartitionMapping, StaticPartitionsDefinition

from maptca.sim.tasks import LH_TASKS, VARIANTS

# lh1, lh2, lh3, lh4, lh1_unseen, lh2_unseen (the keys of maptca.sim.tasks.VARIANTS, in that order).
variant_partitions = StaticPartitionsDefinition(list(VARIANTS))
# lh1..lh4: the baselines learn from LH teleop demos of the seen objects only
task_partitions = StaticPartitionsDefinition(list(LH_TASKS))
# a baseline trained on a task is evaluated on every variant of it (lh1 -> lh1, lh1_unseen)
task_to_variants = StaticPartitionMapping({t: [v for v, (task, _) in VARIANTS.items() if task == t] for t in LH_TASKS})


def seen_task(partition: str) -> str:
    """The seen task a partition key of either definition belongs to (``lh1_unseen`` -> ``lh1``)."""
    task, _ = VARIANTS[partition] if partition in VARIANTS else (partition, ())
    if task not in LH_TASKS:
        raise ValueError(f"unknown partition {partition!r}; valid: {list(VARIANTS)}")
    return task
