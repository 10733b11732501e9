"""Success of the scripted operator per LH task variant, per PA, per arm, over randomised seeds.

    python -m benchmarks.operator_success [--quick] [--episodes N] [--variants lh1,lh2_unseen]

The last line printed is one JSON object: per variant the success rate of every reference-plan step
(``"{arm}/{pa}/{object}"``) and of the whole task, plus ``pull`` (no LH plan has it: each arm opens LH#2's
closed drawer), then ``min_pa_success`` over the seen variants and pull, and ``min_pa_success_unseen``. Target: every PA of every seen task >= 0.95.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict

from tqdm import tqdm

from maptca.sim.env import BimanualEnv, EnvConfig
from maptca.sim.tasks import VARIANTS, variant
from maptca.teleop.scripted import ScriptedOperator, run_pa


RECORDING_SCENES = ("lh3_mirror",)


def run_variant(name: str, episodes: int, seed0: int = 1000) -> dict:
    task, objects = variant(name) if name in VARIANTS else (name, ())
    env = BimanualEnv(EnvConfig(task=task, objects=objects, action_mode="task", track_pa=False))
    wins: dict[str, int] = defaultdict(int)
    full = 0
    steps = 0
    t0 = time.perf_counter()
    for k in tqdm(range(episodes), desc=name, file=sys.stderr, leave=False):
        env.reset(seed=seed0 + k)
        ep = ScriptedOperator(env).run_task(record=False)
        for key, ok in ep.pa_results.items():
            wins[key] += int(ok)
        full += int(ep.success)
        steps += env.steps
    return {
        "task": task, "objects": list(objects), "episodes": episodes,
        "pa_success": {k: round(v / episodes, 3) for k, v in wins.items()},
        "task_success": round(full / episodes, 3),
        "mean_episode_steps": round(steps / episodes, 1),
        "seconds": round(time.perf_counter() - t0, 1),
    }


def run_pull(episodes: int, seed0: int = 2000) -> dict:
    """Pull is no step of the four LH plans: it is measured on its own, each arm opening LH#2's closed drawer."""
    env = BimanualEnv(EnvConfig(task="lh2", action_mode="task", track_pa=False, drawer_start=0.0))
    rates = {}
    for arm in ("left", "right"):
        wins = 0
        for k in tqdm(range(episodes), desc=f"pull/{arm}", file=sys.stderr, leave=False):
            env.reset(seed=seed0 + k)
            wins += int(run_pa(env, "pull", arm, record=False).pa_results[f"{arm}/pull/drawer"])
        rates[f"{arm}/pull/drawer"] = round(wins / episodes, 3)
    return {"task": "lh2", "drawer_start": 0.0, "episodes": episodes, "pa_success": rates}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 episodes per variant (about a minute)")
    ap.add_argument("--episodes", type=int, default=None, help="episodes per variant (default 50, quick 2)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated scene variants")
    args = ap.parse_args(argv)
    n = args.episodes or (2 if args.quick else 50)
    names = [v for v in args.variants.split(",") if v]
    for v in names:
        variant(v)
    results = {}
    for v in names:
        results[v] = run_variant(v, n)
        r = results[v]
        print(f"{v}: task {r['task_success']:.2f}, worst PA {min(r['pa_success'].values()):.2f} "
              f"({r['seconds']} s)", flush=True)
    results["pull"] = run_pull(n)
    print(f"pull: worst arm {min(results['pull']['pa_success'].values()):.2f}", flush=True)
    # scenes only the DPA recording uses (not tasks of Table I): reported, not part of min_pa_success
    recording = {name: run_variant(name, n) for name in RECORDING_SCENES}
    for name, r in recording.items():
        print(f"{name} (recording scene): task {r['task_success']:.2f}, worst PA {min(r['pa_success'].values()):.2f}",
              flush=True)
    seen = [min(r["pa_success"].values()) for v, r in results.items() if not v.endswith("_unseen")]
    unseen = [min(r["pa_success"].values()) for v, r in results.items() if v.endswith("_unseen")]
    out = {"episodes_per_variant": n, "variants": results, "recording_scenes": recording,
           "min_pa_success": min(seen) if seen else None,
           "min_pa_success_unseen": min(unseen) if unseen else None,
           "min_pa_success_recording_scenes": min(min(r["pa_success"].values()) for r in recording.values())}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
