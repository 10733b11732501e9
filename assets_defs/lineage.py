"""Reading what upstream assets left: their artifact paths, and which partitions a check is about."""

from __future__ import annotations

from dagster import AssetKey


def latest_path(context, key: AssetKey) -> str:
    """The ``path`` metadata of the latest materialization of asset `key` (its artifact folder)."""
    record = context.instance.get_latest_materialization_event(key)
    meta = record.asset_materialization.metadata if record and record.asset_materialization else {}
    if "path" not in meta:
        raise FileNotFoundError(f"asset {key.to_user_string()!r} has no materialization with a path yet")
    return str(meta["path"].value)


def check_partitions(context, key: AssetKey) -> list[str]:
    """The partitions an asset check run is about: the run's partition, or every materialized one."""
    tags = context.run.tags if context.run else {}
    if "dagster/partition" in tags:
        return [tags["dagster/partition"]]
    return sorted(context.instance.get_materialized_partitions(key))
