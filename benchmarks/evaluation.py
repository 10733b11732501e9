"""Evaluation throughput: closed-loop episodes of a TCA policy, many envs at once against one env at a time.

Both modes run `maptca.eval.rollout.evaluate_policy` (the code ``eval_report`` runs) on the same seeds with the
same policy: *serial* steps one env in this process (``num_envs=1``, no worker); *parallel* steps `--envs`
envs on `--workers` processes with one batched policy call per step (the ``eval_report`` default). Rounds
alternate the two and are summarised by medians (these machines are shared: compare the ratio,
``parallel_vs_serial``, not the absolute rates). Episodes run to their horizon unless the plan finishes first.

Policy: ``<output-root>/dappo_checkpoint/lh1/policy.pt`` when it exists (what ``make run`` trained), else an
untrained policy of the `default` preset's sizes built on two LH teleop demos (a few seconds): inference cost
is what matters here, not the policy's skill. The last line printed is one JSON object.

    python -m benchmarks.evaluation [--quick] [--envs 8] [--workers 2] [--episodes 16] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from benchmarks.sim_throughput import _busy_cpu_seconds
from benchmarks.report import finish

TARGETS = {"parallel_vs_serial": 1.7}


def _log(msg: str) -> None:
    print(f"[evaluation] {msg}", flush=True)


def _policy_and_spec(output_root: str):
    from maptca.planner.schema import PlannerReply
    from maptca.policy.runtime import PolicyEnvSpec, va_options
    from maptca.sim.tasks import variant
    from maptca.train.checkpoint import load_policy

    task, objects = variant("lh1")
    ckpt = Path(output_root) / "dappo_checkpoint" / "lh1" / "policy.pt"
    plan = Path(output_root) / "planner" / "lh1" / "plan.json"
    if ckpt.exists() and plan.exists():
        policy, meta = load_policy(ckpt)
        reply = PlannerReply.model_validate(json.loads(plan.read_text())["reply"])
        source = str(ckpt)
    else:
        import tempfile

        from benchmarks.training import SIZES
        from maptca.baselines.handwritten import hand_written_reply
        from maptca.baselines.teleop import record_teleop_demo
        from maptca.planner.lh_demo_io import write_lh_demos
        from maptca.sim.nominal import scene_bodies
        from maptca.planner.reward import to_pa_steps
        from maptca.rag.embedder import Embedder
        from maptca.train.build import build_policy, embed_plan
        from maptca.train.demos import load_lh_demo
        from maptca.train.stages import demo_horizon

        reply = hand_written_reply(task)
        root = Path(tempfile.mkdtemp()) / "lh_teleop_lh1"
        write_lh_demos([record_teleop_demo(task, s) for s in (0, 1)], root, "bench/lh_teleop_lh1", 25, "bench",
                       scene_bodies(task, objects), {"task": task})
        horizon = demo_horizon(root, 1.5)
        episodes = load_lh_demo(root, task, horizon, to_pa_steps(reply))
        policy = build_policy(episodes, reply, embed_plan(reply, objects, Embedder()), SIZES)
        meta, source = {"horizon": horizon}, "untrained (default sizes)"
    spec = PolicyEnvSpec(task, tuple(objects), reply.model_dump_json(), int(meta["horizon"]),
                         policy.config.max_plan_steps, **va_options(policy.config))
    return policy, spec, source


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="8 episodes, 1 round")
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=None, help="episodes per mode and round (default 16)")
    ap.add_argument("--rounds", type=int, default=None, help="alternating rounds (default 2)")
    ap.add_argument("--output-root", default="outputs")
    args = ap.parse_args(argv)
    episodes = args.episodes or (8 if args.quick else 16)
    rounds = args.rounds or (1 if args.quick else 2)
    from maptca.eval.rollout import evaluate_policy

    t_start = time.perf_counter()
    policy, spec, source = _policy_and_spec(args.output_root)
    _log(f"policy: {source}; horizon {spec.horizon}; {episodes} episodes x {rounds} rounds per mode")
    seeds = list(range(30_000, 30_000 + episodes))
    rates = {"serial": [], "parallel": []}
    steps = {}
    b0, w0 = _busy_cpu_seconds(), time.perf_counter()
    for r in range(rounds):
        for mode, (n, workers) in (("parallel", (args.envs, args.workers)), ("serial", (1, 0))):
            t0 = time.perf_counter()
            result = evaluate_policy(policy, spec, seeds, num_envs=n, num_workers=workers, progress=False)
            dt = time.perf_counter() - t0
            rates[mode].append(episodes / dt)
            steps[mode] = int(result.lengths.sum())
            _log(f"round {r + 1} {mode}: {episodes / dt:.3f} episodes/s ({steps[mode] / dt:.0f} env steps/s)")
    b1, w1 = _busy_cpu_seconds(), time.perf_counter()
    par, ser = statistics.median(rates["parallel"]), statistics.median(rates["serial"])
    out = {"episodes_per_s": round(par, 4), "serial_episodes_per_s": round(ser, 4),
           "parallel_vs_serial": round(par / ser, 3), "rounds_parallel_vs_serial":
               [round(p / s, 3) for p, s in zip(rates["parallel"], rates["serial"])],
           "env_steps_per_episode": round(steps["parallel"] / episodes, 1), "envs": args.envs, "workers": args.workers,
           "episodes": episodes, "rounds": rounds, "policy": source,
           "machine_busy_cores": None if b0 is None else round((b1 - b0) / (w1 - w0), 2),
           "seconds": round(time.perf_counter() - t_start, 1), "targets": TARGETS}
    return finish(out, TARGETS)


if __name__ == "__main__":
    main(sys.argv[1:])
