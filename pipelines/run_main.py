"""Materializes every asset for every scene variant against the persistent Dagster instance at $DAGSTER_HOME.

    python -m pipelines.run_main --preset default [--partitions lh1 lh3] [--set pa_dataset.rounds=3]
        [--output-root outputs] [--datasets-root datasets] [--only eval_report table_ii] [--force]

Incremental: an asset is recomputed (for a partition) only when it has no materialization there yet, when its
code version or its config (preset section plus resource config) changed since, when the artifact its
``path`` metadata names is gone, or when an asset it depends on changed after it (materialized since, and not
to the same content hash); so whatever is downstream of a recomputed asset that changed is recomputed with it.
Assets run in dependency order, one Dagster run per stale asset and partition, each judged once the assets it
depends on have run.
The runs show up in the Dagster UI (``make dev``) because both use the same $DAGSTER_HOME.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import inspect
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pydantic
from dagster import AssetKey, AssetRecordsFilter, AssetSelection, DagsterInstance, DataProvenance, materialize

from assets_defs import ALL_ASSETS, ALL_CHECKS, Storage
from assets_defs.partitions import seen_task, variant_partitions
from assets_defs.presets import PRESETS, run_config
from pipelines.dagster_home import ensure_dagster_home

CODE_VERSION_TAG = "dagster/code_version"
DATA_VERSION_TAG = "dagster/data_version"
CONFIG_TAG = "maptca/config_hashes"   # run tag: JSON {asset key: hash of the config it ran with}
UNPARTITIONED = "-"


def config_hashes(config: dict[str, Any], storage: Storage) -> dict[str, str]:
    """Per asset key: a short hash of its op config section plus the resource config."""
    out = {}
    for assets_def in ALL_ASSETS:
        for key in assets_def.keys:
            section = config.get("ops", {}).get(key.to_python_identifier())
            blob = json.dumps({"op": section, "storage": storage.model_dump()}, sort_keys=True, default=str)
            out[key.to_user_string()] = hashlib.sha256(blob.encode()).hexdigest()[:12]
    return out


@functools.cache   # derived from ALL_ASSETS, which is fixed at import: computed once, read everywhere
def _assets_by_key() -> dict[AssetKey, Any]:
    return {k: a for a in ALL_ASSETS for k in a.keys}


@functools.cache
def _upstream(key: AssetKey) -> tuple[AssetKey, ...]:
    spec = next(s for s in _assets_by_key()[key].specs if s.key == key)
    return tuple(d.asset_key for d in spec.deps)


def stages() -> list[tuple[Any, list[AssetKey]]]:
    """The asset keys in dependency order, cut into stages of (partitions definition or None, keys): each stage
    runs once (unpartitioned) or once per partition of its definition, after the stages it depends on."""
    by_key, order, seen = _assets_by_key(), [], set()

    def visit(k: AssetKey) -> None:
        if k in seen:
            return
        seen.add(k)
        for u in _upstream(k):
            if u in by_key:
                visit(u)
        order.append(k)

    for k in by_key:
        visit(k)
    out: list[tuple[Any, list[AssetKey]]] = []
    for k in order:
        pdef = by_key[k].partitions_def
        if out and out[-1][0] == pdef:
            out[-1][1].append(k)
        else:
            out.append((pdef, [k]))
    return out


def stage_partitions(pdef, partitions: Sequence[str]) -> list[str | None]:
    """The partitions of a stage for the requested scene variants: [None] unpartitioned; the variants
    themselves; or, for the seen-task definition of the baselines, the seen tasks they belong to."""
    if pdef is None:
        return [None]
    keys = pdef.get_partition_keys()
    if all(p in keys for p in partitions):
        return [k for k in keys if k in partitions]
    return [k for k in keys if k in {seen_task(p) for p in partitions}]


def _upstream_partition(pdef, partition: str | None) -> str | None:
    """The partition of an upstream asset (definition `pdef`) that a partition downstream reads."""
    if pdef is None or partition is None:
        return None
    return partition if partition in pdef.get_partition_keys() else seen_task(partition)


def config_class(assets_def):
    """The Pythonic `Config` class of an asset's `config` parameter, or None."""
    param = inspect.signature(assets_def.op.compute_fn.decorated_fn).parameters.get("config")
    return None if param is None else param.annotation


def validate_config(config: dict[str, Any]) -> None:
    """Builds every asset's config section into its Config class, so that a bad value (a negative episode
    count, an unknown backend, a misspelt field) is rejected before any work starts, naming asset, field
    and value."""
    for assets_def in ALL_ASSETS:
        cls = config_class(assets_def)
        for key in assets_def.keys:
            section = config.get("ops", {}).get(key.to_python_identifier(), {}).get("config", {})
            if cls is None:
                continue
            unknown = sorted(set(section) - set(cls.model_fields))
            if unknown:
                raise ValueError(f"{key.to_user_string()}: unknown config fields {unknown}; valid fields: "
                                 f"{sorted(cls.model_fields)}")
            try:
                cls(**section)
            except pydantic.ValidationError as e:
                problems = "; ".join(f"{'.'.join(str(x) for x in err['loc'])} = {err.get('input')!r}: {err['msg']}"
                                     for err in e.errors())
                raise ValueError(f"{key.to_user_string()} config rejected: {problems}") from None


def _latest(instance: DagsterInstance, key: AssetKey, partition: str | None):
    flt = AssetRecordsFilter(asset_key=key, asset_partitions=[partition] if partition else None)
    records = instance.fetch_materializations(flt, limit=1).records
    return records[0] if records else None


def _is_stale(instance: DagsterInstance, key: AssetKey, partition: str | None, hashes: dict[str, str]) -> bool:
    """Whether `key` (at `partition`, None when unpartitioned) must be recomputed (see the module doc)."""
    by_key = _assets_by_key()
    record = _latest(instance, key, partition)
    if record is None or record.asset_materialization is None:
        return True
    mat = record.asset_materialization
    if mat.tags.get(CODE_VERSION_TAG) != by_key[key].code_versions_by_key.get(key):
        return True
    run = instance.get_run_by_id(record.run_id)
    ran_with = json.loads(run.tags.get(CONFIG_TAG, "{}")) if run else {}
    if ran_with.get(key.to_user_string()) != hashes[key.to_user_string()]:
        return True
    path = mat.metadata.get("path")
    if path is not None and not Path(str(path.value)).exists():
        return True
    return any(_upstream_changed(instance, mat, record.timestamp, up, partition)
               for up in _upstream(key) if up in by_key)


def _upstream_changed(instance: DagsterInstance, mat, materialized_at: float, up: AssetKey,
                      partition: str | None) -> bool:
    """Whether upstream `up` changed since `mat` (the downstream materialization at `partition`) read it.

    An upstream materialized since then counts as changed unless it carries a content hash (a user-provided
    data version: scene, DPA, D_RAG, plan, reward) equal to the one `mat` recorded reading: recomputing an
    upstream to the same bytes (a comment edited in a module it hashes) does not retrain what lies below it.
    A version Dagster derived from code and inputs says only that the recipe is the same, so it never counts
    as unchanged. An unpartitioned asset reading every partition of `up` counts with its newest partition.
    """
    up_pdef = _assets_by_key()[up].partitions_def
    up_partition = _upstream_partition(up_pdef, partition)
    up_record = _latest(instance, up, up_partition)
    if up_record is None or up_record.timestamp <= materialized_at:
        return False
    if up_pdef is not None and up_partition is None:
        return True
    up_tags = up_record.asset_materialization.tags
    up_provenance, provenance = DataProvenance.from_tags(up_tags), DataProvenance.from_tags(mat.tags)
    read = provenance.input_data_versions.get(up) if provenance is not None else None
    if read is None or up_provenance is None or not up_provenance.is_user_provided:
        return True
    return read.value != input_data_version(up_tags[DATA_VERSION_TAG], partitioned=up_pdef is not None)


def input_data_version(data_version: str, partitioned: bool) -> str:
    """The input data version Dagster records for an upstream materialization read by one downstream
    partition: the version itself, or for a partitioned upstream the sha256 over the versions of the
    partitions read (here one), as dagster's DataVersionCache computes it."""
    return hashlib.sha256(data_version.encode()).hexdigest() if partitioned else data_version


def run(preset: str, partitions: Sequence[str] | None = None, output_root: str = "outputs",
        force: bool = False, log_level: str = "WARNING", datasets_root: str = "datasets",
        overrides: Sequence[str] = (), only: Sequence[str] = ()) -> dict[str, list[str]]:
    """Materializes what is stale, stage by stage; returns {partition or "-": materialized asset keys}.

    Unpartitioned assets are listed under ``"-"``. `overrides` are ``"asset.field=value"`` settings on top of
    the preset (value parsed as JSON, else a string). `only` restricts the run to these assets (what is stale
    among them; their upstream assets are used as they are on disk). `log_level` is the Dagster console logger's level (all
    events still land in the instance and the UI).
    """
    config = apply_overrides(run_config(preset), overrides)
    validate_config(config)
    config.setdefault("loggers", {"console": {"config": {"log_level": log_level}}})
    partitions = list(partitions or variant_partitions.get_partition_keys())
    bad = [p for p in partitions if p not in variant_partitions.get_partition_keys()]
    if bad:
        raise ValueError(f"unknown partitions {bad}; valid partitions: {variant_partitions.get_partition_keys()}")
    known = {k.to_user_string() for a in ALL_ASSETS for k in a.keys}
    unknown = sorted(set(only) - known)
    if unknown:
        raise ValueError(f"unknown assets {unknown} in only; valid assets: {sorted(known)}")
    ensure_dagster_home()
    instance = DagsterInstance.get()
    storage = Storage(root=output_root, datasets_root=datasets_root)
    hashes = config_hashes(config, storage)
    tags = {"maptca/preset": preset, CONFIG_TAG: json.dumps(hashes, sort_keys=True)}
    done: dict[str, list[str]] = {}
    for pdef, keys in stages():
        for partition in stage_partitions(pdef, partitions):
            label = partition or UNPARTITIONED
            done.setdefault(label, [])
            # one run per stale asset, in dependency order, each judged after its upstream ran: an upstream
            # recomputed to the same content hash (a refactored planner writing the same plan) leaves the
            # assets below it as they are
            for k in keys:
                if only and k.to_user_string() not in only:
                    continue
                if not (force or _is_stale(instance, k, partition, hashes)):
                    continue
                t0 = time.perf_counter()
                result = materialize([*ALL_ASSETS, *ALL_CHECKS], instance=instance, partition_key=partition,
                                     run_config=_config_for(config, [k]), resources={"storage": storage},
                                     selection=AssetSelection.assets(k), tags=tags)
                names = sorted(e.asset_key.to_user_string() for e in result.get_asset_materialization_events())
                print(f"{label}: materialized {', '.join(names)} in {time.perf_counter() - t0:.1f} s "
                      f"(run {result.run_id[:8]}, preset {preset})", flush=True)
                done[label] += names
    for label, names in done.items():
        if not names:
            print(f"{label}: up to date, nothing recomputed")
    return done


def apply_overrides(config: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """`config` with each ``"asset.field=value"`` of `overrides` set in its op config."""
    names = {k.to_python_identifier() for a in ALL_ASSETS for k in a.keys}
    for item in overrides:
        target, sep, raw = item.partition("=")
        op, dot, field = target.partition(".")
        if not sep or not dot or not field:
            raise ValueError(f"override {item!r} must look like 'asset.field=value'")
        if op not in names:
            raise ValueError(f"override {item!r}: unknown asset {op!r}; valid assets: {sorted(names)}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = config.setdefault("ops", {}).setdefault(op, {}).setdefault("config", {})
        *sections, leaf = field.split(".")   # "tca_checkpoint.bc.epochs=3": a field of a nested section
        for section in sections:
            node = node.setdefault(section, {})
        node[leaf] = value
    return config


def _config_for(config: dict[str, Any], keys: list[AssetKey]) -> dict[str, Any]:
    """The run config restricted to the ops of `keys` (Dagster rejects config for ops not in the run)."""
    names = {k.to_python_identifier() for k in keys}
    return {**config, "ops": {op: c for op, c in config.get("ops", {}).items() if op in names}}


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m pipelines.run_main", description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="default", choices=sorted(PRESETS))
    parser.add_argument("--partitions", nargs="+", default=None, help="subset of scene variants (default: all)")
    parser.add_argument("--output-root", default="outputs", help="artifact root (the Storage resource)")
    parser.add_argument("--datasets-root", default="datasets", help="LeRobot dataset root (the Storage resource)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="ASSET.FIELD=VALUE",
                        help="override one config field of the preset, e.g. --set pa_dataset.rounds=3")
    parser.add_argument("--only", nargs="+", default=(), metavar="ASSET",
                        help="materialize only these assets (if stale), e.g. --only eval_report table_ii")
    parser.add_argument("--force", action="store_true", help="recompute everything, even what is up to date")
    parser.add_argument("--log-level", default="WARNING", help="Dagster console log level (e.g. INFO, DEBUG)")
    args = parser.parse_args(argv)
    run(args.preset, args.partitions, args.output_root, args.force, args.log_level, args.datasets_root,
        args.overrides, args.only)
    print_results(args.output_root)


def print_results(output_root: str) -> None:
    """Where to look after a run: Table II, the MLflow store, the two UIs."""
    root = Path(output_root).resolve()
    table = root / "table_ii" / "table_ii.md"
    print(f"\nTable II: {table if table.exists() else '(not materialized yet)'}"
          f"\nEvaluation reports and rerun recordings: {root / 'eval_report'}/<variant>/"
          f"\nMLflow store: {root / 'mlflow'} (make mlflow-ui, then http://127.0.0.1:5000)"
          f"\nDagster UI: make dev (http://127.0.0.1:3000); both at once: make ui")


if __name__ == "__main__":
    main()
