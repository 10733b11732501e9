"""Materializes every asset for every scene variant against the persistent Dagster instance at $DAGSTER_HOME.

    python -m pipelines.run_main --preset default [--partitions lh1 lh3] [--output-root outputs] [--force]

Incremental: an asset is recomputed for a partition only when it has no materialization there yet, when its
code version or its config (preset section plus resource config) changed since, or when the artifact its
``path`` metadata names is gone; whatever is downstream of a recomputed asset is recomputed with it.
The runs show up in the Dagster UI (``make dev``) because both use the same $DAGSTER_HOME.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dagster import AssetKey, AssetRecordsFilter, AssetSelection, DagsterInstance, materialize

from assets_defs import ALL_ASSETS, Storage
from assets_defs.partitions import variant_partitions
from assets_defs.presets import PRESETS, run_config

CODE_VERSION_TAG = "dagster/code_version"
CONFIG_TAG = "maptca/config_hashes"   # run tag: JSON {asset key: hash of the config it ran with}


def ensure_dagster_home() -> Path:
    """Resolves $DAGSTER_HOME (default ./.dagster_home), creating it and a dagster.yaml if missing (telemetry
    off: these machines are offline)."""
    home = Path(os.environ.get("DAGSTER_HOME") or ".dagster_home").resolve()
    home.mkdir(parents=True, exist_ok=True)
    cfg = home / "dagster.yaml"
    if not cfg.exists():
        cfg.write_text("telemetry:\n  enabled: false\n")
    os.environ["DAGSTER_HOME"] = str(home)
    return home


def config_hashes(config: dict[str, Any], storage: Storage) -> dict[str, str]:
    """Per asset key: a short hash of its op config section plus the resource config."""
    out = {}
    for assets_def in ALL_ASSETS:
        for key in assets_def.keys:
            section = config.get("ops", {}).get(key.to_python_identifier())
            blob = json.dumps({"op": section, "storage": str(storage.path())}, sort_keys=True, default=str)
            out[key.to_user_string()] = hashlib.sha256(blob.encode()).hexdigest()[:12]
    return out


def stale_keys(instance: DagsterInstance, partition: str, hashes: dict[str, str]) -> list[AssetKey]:
    """Asset keys whose latest materialization of `partition` is missing or out of date (see module doc)."""
    stale = []
    for assets_def in ALL_ASSETS:
        for key in assets_def.keys:
            if _is_stale(instance, key, partition, assets_def.code_versions_by_key.get(key), hashes):
                stale.append(key)
    return stale


def _is_stale(instance: DagsterInstance, key: AssetKey, partition: str, code_version: str | None,
              hashes: dict[str, str]) -> bool:
    records = instance.fetch_materializations(
        AssetRecordsFilter(asset_key=key, asset_partitions=[partition]), limit=1).records
    if not records:
        return True
    mat = records[0].asset_materialization
    if mat is None or mat.tags.get(CODE_VERSION_TAG) != code_version:
        return True
    run = instance.get_run_by_id(records[0].run_id)
    ran_with = json.loads(run.tags.get(CONFIG_TAG, "{}")) if run else {}
    if ran_with.get(key.to_user_string()) != hashes[key.to_user_string()]:
        return True
    path = mat.metadata.get("path")
    return path is not None and not Path(str(path.value)).exists()


def run(preset: str, partitions: Sequence[str] | None = None, output_root: str = "outputs",
        force: bool = False, log_level: str = "WARNING") -> dict[str, list[str]]:
    """Materializes the stale assets of each partition; returns {partition: materialized asset keys}.

    `log_level` is the Dagster console logger's level (all events still land in the instance and the UI).
    """
    config = run_config(preset)
    config.setdefault("loggers", {"console": {"config": {"log_level": log_level}}})
    partitions = list(partitions or variant_partitions.get_partition_keys())
    bad = [p for p in partitions if p not in variant_partitions.get_partition_keys()]
    if bad:
        raise ValueError(f"unknown partitions {bad}; valid partitions: {variant_partitions.get_partition_keys()}")
    ensure_dagster_home()
    instance = DagsterInstance.get()
    storage = Storage(root=output_root)
    hashes = config_hashes(config, storage)
    done: dict[str, list[str]] = {}
    for partition in partitions:
        keys = [k for a in ALL_ASSETS for k in a.keys] if force else stale_keys(instance, partition, hashes)
        if not keys:
            print(f"{partition}: up to date, nothing recomputed")
            done[partition] = []
            continue
        selection = AssetSelection.assets(*keys).downstream()
        t0 = time.perf_counter()
        result = materialize(ALL_ASSETS, instance=instance, partition_key=partition, run_config=config,
                             resources={"storage": storage}, selection=selection,
                             tags={"maptca/preset": preset, CONFIG_TAG: json.dumps(hashes, sort_keys=True)})
        names = sorted(e.asset_key.to_user_string() for e in result.get_asset_materialization_events())
        print(f"{partition}: materialized {', '.join(names)} in {time.perf_counter() - t0:.1f} s "
              f"(run {result.run_id[:8]}, preset {preset})")
        done[partition] = names
    return done


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m pipelines.run_main", description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="default", choices=sorted(PRESETS))
    parser.add_argument("--partitions", nargs="+", default=None, help="subset of scene variants (default: all)")
    parser.add_argument("--output-root", default="outputs", help="artifact root (the Storage resource)")
    parser.add_argument("--force", action="store_true", help="recompute everything, even what is up to date")
    parser.add_argument("--log-level", default="WARNING", help="Dagster console log level (e.g. INFO, DEBUG)")
    args = parser.parse_args(argv)
    run(args.preset, args.partitions, args.output_root, args.force, args.log_level)


if __name__ == "__main__":
    main()
