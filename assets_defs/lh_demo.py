"""The ``lh_demo`` asset: whole-task demos synthesised from retargeted DPA episodes for each variant's plan."""

# No `from __future__ import annotations` here: Dagster checks the `context` annotation at definition time.
import json

import numpy as np
from dagster import (AssetCheckExecutionContext, AssetCheckResult, AssetCheckSeverity, AssetExecutionContext, Config,
                     MaterializeResult, MetadataValue, asset, asset_check)
from pydantic import Field

from assets_defs.code_version import code_version_of
from assets_defs.pa_dataset import pa_dataset
from assets_defs.partitions import variant_partitions
from assets_defs.planner import _load_reply, lh_plan, r_llm
from assets_defs.lineage import check_partitions, latest_path
from assets_defs.resources import Storage
from maptca.data.dpa import load_lerobot, read_columns
from maptca.data.features import REWARD
from maptca.planner.demo import DPASource, synthesize
from maptca.planner.lh_demo_io import LH_META, write_lh_demos
from maptca.sim.nominal import scene_bodies
from maptca.planner.sanity import reward_rises
from maptca.sim.tasks import TASKS, variant

LH_DEMO_CODE_VERSION = code_version_of("maptca.planner.demo", "maptca.planner.lh_demo_io", "maptca.planner.reward",
                                       "maptca.teleop.scripted", "maptca.sim.env", "maptca.sim.nominal")
SUCCESS_TARGET = 0.9


class LHDemoConfig(Config):
    """How many demos to keep, and how many tries that may take."""

    demos: int = Field(default=4, ge=1, description="successful LH demos to keep per variant")
    max_tries: int = Field(default=16, ge=1, description="synthesis attempts per variant (randomised scenes)")
    seed: int = Field(default=0, description="seed of the first attempt's scene")


def collect_demos_until(record, config: LHDemoConfig, log) -> list:
    """`record(seed)` on seeds from `config.seed` until `config.demos` succeeded or `config.max_tries` ran."""
    demos = []
    for k in range(config.max_tries):
        d = record(config.seed + k)
        demos.append(d)
        log.info(f"demo {k + 1}: success={d.success}, {len(d.reward)} frames")
        if sum(x.success for x in demos) >= config.demos:
            break
    return demos


@asset(partitions_def=variant_partitions, code_version=LH_DEMO_CODE_VERSION, group_name="planner",
       kinds={"lerobot"}, deps=[lh_plan, r_llm, pa_dataset])
def lh_demo(context: AssetExecutionContext, config: LHDemoConfig, storage: Storage) -> MaterializeResult:
    """LH_demo: whole-task (s_t, a_t) demos with R_LLM per step, synthesised from retargeted DPA episodes."""
    partition = context.partition_key
    task, objects = variant(partition)
    reply = _load_reply(str(storage.path("planner", partition)))
    source = DPASource.load(latest_path(context, pa_dataset.key))
    demos = collect_demos_until(lambda seed: synthesize(task, objects, reply, source, seed=seed), config, context.log)
    wins = sum(d.success for d in demos)
    bodies = scene_bodies(task, objects)
    root = storage.dataset_path(f"maptca/lh_demo_{partition}")
    rate = wins / len(demos)
    write_lh_demos(demos, root, f"maptca/lh_demo_{partition}", fps=25, request=TASKS[task].request, bodies=bodies,
                   meta={"task": task, "objects": list(objects), "success_rate": rate, "tries": len(demos)})
    kept = [d for d in demos if d.success]
    return MaterializeResult(metadata={
        "path": MetadataValue.path(str(root)), "demos": len(kept), "tries": len(demos),
        "demo_success": round(rate, 3), "frames": int(sum(len(d.reward) for d in kept)),
        "reward_first_last": MetadataValue.json([[round(float(d.reward[0]), 3), round(float(d.reward[-1]), 3)]
                                                 for d in kept]),
        "failed_pas": MetadataValue.json([[k for k, v in d.pa_results.items() if not v] for d in demos if not d.success]),
    })


def lh_dataset_check(assets_def, root_of, name: str, what: str):
    """A blocking asset check on a dataset of whole-task demos in LH_demo's format (`root_of(storage, partition)`):
    it loads with lerobot, holds exactly the successful demos its metadata lists, and each one's reward rose."""

    @asset_check(asset=assets_def, name=name, blocking=True,
                 description=f"loads with lerobot; every kept {what} met all its PAs' success conditions and its "
                             "reward rose")
    def _check(context: AssetCheckExecutionContext, storage: Storage) -> AssetCheckResult:
        problems, episodes = [], 0
        for partition in check_partitions(context, assets_def.key):
            root = root_of(storage, partition)
            try:
                ds = load_lerobot(root)
                meta = json.loads((root / LH_META).read_text())
            except Exception as e:  # noqa: BLE001 - any failure to load is the finding
                problems.append(f"{partition}: does not load: {type(e).__name__}: {e}")
                continue
            episodes += ds.num_episodes
            kept = [d for d in meta["demos"] if d["success"]]
            if ds.num_episodes != len(kept):
                problems.append(f"{partition}: {ds.num_episodes} episodes on disk, {len(kept)} successful demos in "
                                "the metadata")
            data = read_columns(ds, "episode_index", REWARD)
            ep, r = data["episode_index"].reshape(-1), data[REWARD].reshape(-1)
            for e in np.unique(ep):
                rises, first, last = reward_rises(r[ep == e])
                if not rises:
                    problems.append(f"{partition} episode {int(e)}: the reward does not rise ({first:.2f} -> {last:.2f})")
        return AssetCheckResult(passed=not problems, severity=AssetCheckSeverity.ERROR,
                                metadata={"problems": MetadataValue.md("\n".join(f"- {p}" for p in problems) or "none"),
                                          "episodes": episodes})

    return _check


lh_demo_sound = lh_dataset_check(lh_demo, lambda storage, p: storage.dataset_path(f"maptca/lh_demo_{p}"),
                                 "lh_demo_sound", "LH demo")


@asset_check(asset=lh_demo, blocking=False, description=f"demo success rate >= {SUCCESS_TARGET}")
def lh_demo_success_rate(context: AssetCheckExecutionContext, storage: Storage) -> AssetCheckResult:
    rates = {}
    for partition in check_partitions(context, lh_demo.key):
        meta = json.loads((storage.dataset_path(f"maptca/lh_demo_{partition}") / LH_META).read_text())
        rates[partition] = float(meta["success_rate"])
    return AssetCheckResult(passed=all(r >= SUCCESS_TARGET for r in rates.values()), severity=AssetCheckSeverity.WARN,
                            metadata={"demo_success": MetadataValue.json(rates)})
