"""Training throughput of the TCA policy on one LH task: behavior cloning and DA-PPO, and what learning costs
DA-PPO on top of collecting its experience.

Measures, on lh1 with the `default` preset's policy sizes and the trainers' default configs:
  (a) BC: `train_bc` on the LH demos' windowed samples (batch 256, obs noise on, a checkpoint per epoch), in
      training samples per second (per epoch: samples / epoch wall time, median over the epochs after the first);
  (b) rollout: `collect_rollout` alone (seeded reset of every env, then the policy's sampling inference and
      `VectorEnv` steps), in env steps per second;
  (c) DA-PPO: `collect_rollout` then `update` (GAE, eqs. 4 and 5, the clipped loss, `update_epochs` passes of
      minibatches, each with a demo minibatch), i.e. one `train_dappo` iteration after the critic warm-up,
      without its checkpoint, in env steps per second including learning.
(b) and (c) share one `VectorEnv` (`--envs` envs on `--workers` processes, the DA-PPO defaults) and the same
policy, interleaved in rounds and summarised by medians, because these machines are shared and noisy: compare
``ppo_vs_rollout`` = (c) / (b), not the absolute rates. BC and the update run on the configs' torch threads
(1) unless ``--threads`` says otherwise; on a shared machine two OpenMP threads can be many times slower than
one (``other_load_cores_*`` says how busy the rest of the machine was). The last line is one JSON object.

Data: the plan at ``<output-root>/planner/lh1/plan.json`` and the LH_demo dataset at
``<datasets-root>/maptca/lh_demo_lh1`` when both exist (and the dataset records ``action.target_pose``);
otherwise everything is built in a temp folder: a smoke DPA (one recording round, as the tests' ``smoke_dpa``),
the Bi-RAG index, the composer plan and two synthesized LH demos (about 20 s).

    python -m benchmarks.training [--quick] [--envs 8] [--workers 2] [--threads 2] [--build]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.report import finish
from benchmarks.sim_throughput import _busy_cpu_seconds, _cpu_seconds

TARGETS = {"ppo_vs_rollout": 0.5}
PARTITION = "lh1"
def _default_sizes() -> dict:
    """The TCA sizes of the `default` preset (what `make run` trains)."""
    from assets_defs.presets import run_config
    from assets_defs.training import BCCheckpointConfig

    bc = BCCheckpointConfig(**run_config("default")["ops"]["bc_checkpoint"]["config"])
    return {"window": bc.window, "d_model": bc.d_model, "n_heads": bc.n_heads, "lh_layers": bc.lh_layers}


SIZES = _default_sizes()
HORIZON_FACTOR = 1.5                                # likewise


def _log(msg: str) -> None:
    print(f"[training] {msg}", flush=True)


def _existing(datasets_root: Path, output_root: Path):
    """(reply, LH_demo root) on disk, or None when either is missing or the dataset predates target poses."""
    from maptca.planner.lh_demo_io import LH_META, TARGET_POSE
    from maptca.planner.schema import PlannerReply

    plan_file = output_root / "planner" / PARTITION / "plan.json"
    root = datasets_root / "maptca" / f"lh_demo_{PARTITION}"
    info = root / "meta" / "info.json"
    if not (plan_file.exists() and info.exists() and (root / LH_META).exists()):
        return None
    if TARGET_POSE not in json.loads(info.read_text()).get("features", {}):
        return None
    return PlannerReply.model_validate(json.loads(plan_file.read_text())["reply"]), root


def _build(tmp: Path, embedder):
    """A smoke DPA (the tests' recording round), the composer plan on it, and two synthesized LH demos."""
    from maptca.data.collect import collect_demos, recording_jobs
    from maptca.data.dpa import write_dpa
    from maptca.planner.backends import BackendConfig
    from maptca.planner.demo import DPASource, synthesize
    from maptca.planner.lh_demo_io import write_lh_demos
    from maptca.planner.planner import plan_request
    from maptca.sim.nominal import scene_bodies
    from maptca.rag.database import RagIndex, build_entries
    from maptca.sim.tasks import TASKS, variant

    task, objects = variant(PARTITION)
    dpa = tmp / "maptca" / "dpa"
    write_dpa(collect_demos(recording_jobs(1, seed=3), workers=2, progress=False), dpa, "maptca/dpa", fps=25,
              config={"rounds": 1})
    index = RagIndex.build(build_entries(dpa), embedder)
    reply = plan_request(TASKS[task].request, task, objects, index, embedder, BackendConfig()).reply
    source = DPASource.load(dpa)
    demos = []
    for seed in range(12):
        demos.append(synthesize(task, objects, reply, source, seed=seed))
        if sum(d.success for d in demos) == 2:
            break
    bodies = scene_bodies(task, objects)
    root = write_lh_demos(demos, tmp / "maptca" / f"lh_demo_{PARTITION}", f"maptca/lh_demo_{PARTITION}", fps=25,
                          request=TASKS[task].request, bodies=bodies,
                          meta={"task": task, "objects": list(objects), "tries": len(demos)})
    return reply, root


def _own_cpu_seconds(worker_pids: list[int]) -> float | None:
    """CPU seconds of this process (all its threads) and of the env workers so far."""
    workers = _cpu_seconds(worker_pids) if worker_pids else 0.0
    return None if workers is None else time.process_time() + workers


def _other_load(b0, c0, b1, c1, seconds: float) -> float | None:
    if None in (b0, c0, b1, c1):
        return None
    return round(max(0.0, ((b1 - b0) - (c1 - c0)) / seconds), 2)


def _other_text(other: float | None) -> str:
    return "" if other is None else f"; other load {other:.2f} cores"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short run (< 60 s, data setup included)")
    ap.add_argument("--envs", type=int, default=None, help="DA-PPO envs (default: DAPPOConfig's, 8)")
    ap.add_argument("--workers", type=int, default=None, help="env processes (default: DAPPOConfig's, 2)")
    ap.add_argument("--rounds", type=int, default=None, help="rollout / DA-PPO measurement pairs")
    ap.add_argument("--rollout-steps", type=int, default=None,
                    help="steps per env per iteration (default: the horizon; --quick: 48)")
    ap.add_argument("--bc-epochs", type=int, default=None)
    ap.add_argument("--bc-samples", type=int, default=None, help="BC on the first N samples (--quick: 1024)")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads of BC and of the DA-PPO update (default: the configs', 1)")
    ap.add_argument("--datasets-root", default="datasets")
    ap.add_argument("--output-root", default="outputs")
    ap.add_argument("--build", action="store_true", help="build the data even when it is on disk")
    args = ap.parse_args(argv)

    from maptca.planner.reward import to_pa_steps
    from maptca.policy.runtime import PolicyEnvSpec
    from maptca.rag.embedder import Embedder
    from maptca.sim.tasks import variant
    from maptca.sim.vector import VectorEnv
    from maptca.train.bc import BCConfig, train_bc
    from maptca.train.build import build_policy, embed_plan
    from maptca.train.dappo import DAPPOConfig, collect_rollout, iteration_seeds, update
    from maptca.train.demos import load_lh_demo, to_samples
    from maptca.train.stages import demo_horizon

    defaults = DAPPOConfig()
    envs = args.envs or defaults.num_envs
    workers = defaults.num_workers if args.workers is None else args.workers
    rounds = args.rounds or (2 if args.quick else 4)
    bc_epochs = args.bc_epochs or (2 if args.quick else 6)
    threads = {} if args.threads is None else {"threads": args.threads}
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    t_start = time.perf_counter()
    task, objects = variant(PARTITION)

    with tempfile.TemporaryDirectory(prefix="maptca-bench-training-") as tmp_name:
        tmp = Path(tmp_name)
        embedder = Embedder()
        found = None if args.build else _existing(Path(args.datasets_root), Path(args.output_root))
        if found is not None:
            (reply, root), source = found, "disk"
        else:
            reply, root = _build(tmp, embedder)
            source = "built"
        horizon = demo_horizon(root, HORIZON_FACTOR)
        episodes = load_lh_demo(root, task, horizon, to_pa_steps(reply))
        torch.manual_seed(0)
        policy = build_policy(episodes, reply, embed_plan(reply, objects, embedder), SIZES)
        S, W = policy.config.max_plan_steps, policy.config.window
        samples = to_samples(episodes, W, S)
        setup_s = time.perf_counter() - t_start
        _log(f"data from {source} ({len(episodes)} LH demos, {len(samples)} samples, horizon {horizon}) in "
             f"{setup_s:.1f} s")

        # (a) BC with the asset's defaults, the samples all in the training split
        bc = BCConfig(epochs=bc_epochs, **threads)
        n_bc = min(len(samples), args.bc_samples or (1024 if args.quick else len(samples)))
        bc_train = samples.take(slice(0, n_bc))
        marks = [time.perf_counter()]
        b0, c0 = _busy_cpu_seconds(), _own_cpu_seconds([])
        train_bc(policy, bc_train, samples.take(slice(0, 0)), bc, tmp / "bc_state.pt", "bench",
                 on_epoch_end=lambda e: marks.append(time.perf_counter()))
        bc_other = _other_load(b0, c0, _busy_cpu_seconds(), _own_cpu_seconds([]), time.perf_counter() - marks[0])
        epoch_s = np.diff(marks)
        bc_rates = [n_bc / s for s in (epoch_s[1:] if len(epoch_s) > 1 else epoch_s)]
        bc_rate = statistics.median(bc_rates)
        _log(f"BC: {bc_epochs} epochs of {n_bc} samples (batch {bc.batch_size}, {bc.threads} threads): "
             f"{bc_rate:.0f} samples/s per epoch" + _other_text(bc_other))

        # (b) rollout alone vs (c) rollout + DA-PPO update, same VectorEnv and policy, interleaved
        steps = args.rollout_steps or (48 if args.quick else horizon)
        ppo = DAPPOConfig(num_envs=envs, num_workers=workers, rollout_steps=steps, **threads)
        spec = PolicyEnvSpec(task, tuple(objects), reply.model_dump_json(), horizon, S)
        demos = samples
        opt = torch.optim.Adam(policy.parameters(), lr=ppo.lr, eps=1e-5)
        gen = torch.Generator().manual_seed(ppo.seed)
        t0 = time.perf_counter()
        res = {"rollout": [], "ppo": []}
        update_s = []
        with VectorEnv(spec, envs, workers) as venv:
            start_s = time.perf_counter() - t0
            _log(f"DA-PPO: {envs} envs on {workers} workers (start {start_s:.1f} s), {steps} steps per env per "
                 f"iteration, minibatch {ppo.minibatch_size}, {ppo.update_epochs} update epochs; {rounds} rounds")
            torch.set_num_threads(1)
            collect_rollout(policy, venv, iteration_seeds(ppo, 0), 4, gen, ppo.reward_scale)   # warm up
            b0, c0, tp0 = _busy_cpu_seconds(), _own_cpu_seconds(venv.worker_pids), time.perf_counter()
            for r in range(rounds):
                torch.set_num_threads(1)   # as train_dappo: the other core steps the worker's envs
                ro = collect_rollout(policy, venv, iteration_seeds(ppo, 2 * r + 1), steps, gen, ppo.reward_scale)
                rollout_rate = ro.steps / ro.seconds

                t1 = time.perf_counter()
                torch.set_num_threads(1)
                ro = collect_rollout(policy, venv, iteration_seeds(ppo, 2 * r + 2), steps, gen, ppo.reward_scale)
                torch.set_num_threads(ppo.threads)
                t2 = time.perf_counter()
                update(policy, opt, ro, demos, ppo, ppo.demo_lambda * ppo.demo_decay ** r, gen)
                t3 = time.perf_counter()
                ppo_rate = ro.steps / (t3 - t1)
                res["rollout"].append(rollout_rate)
                res["ppo"].append(ppo_rate)
                update_s.append(t3 - t2)
                _log(f"round {r + 1}/{rounds}: rollout {rollout_rate:7.1f} steps/s  DA-PPO {ppo_rate:7.1f} steps/s "
                     f"(update {t3 - t2:.2f} s of {t3 - t1:.2f} s)  ratio {ppo_rate / rollout_rate:.3f}")
            ppo_other = _other_load(b0, c0, _busy_cpu_seconds(), _own_cpu_seconds(venv.worker_pids),
                                    time.perf_counter() - tp0)
            _log("DA-PPO rounds done" + _other_text(ppo_other))

    med = {k: statistics.median(v) for k, v in res.items()}
    out = {
        "bc_samples_per_s": round(bc_rate, 1),
        "ppo_env_steps_per_s": round(med["ppo"], 1),
        "rollout_env_steps_per_s": round(med["rollout"], 1),
        "ppo_vs_rollout": round(med["ppo"] / med["rollout"], 4),
        "ppo_update_s": round(statistics.median(update_s), 3),
        "bc": {"samples": n_bc, "epochs": bc_epochs, "batch_size": bc.batch_size, "threads": bc.threads,
               "obs_noise": bc.obs_noise},
        "ppo": {"num_envs": envs, "num_workers": workers, "rollout_steps": steps, "steps_per_iteration": envs * steps,
                "minibatch_size": ppo.minibatch_size, "update_epochs": ppo.update_epochs,
                "demo_batch": ppo.demo_batch, "threads": ppo.threads},
        "policy": {**SIZES, "va_dim": policy.config.va_dim, "max_plan_steps": S,
                   "parameters": sum(p.numel() for p in policy.parameters())},
        "task": PARTITION, "horizon": horizon, "lh_demos": len(episodes), "data": source,
        "setup_s": round(setup_s, 1), "total_s": round(time.perf_counter() - t_start, 1), "rounds": rounds,
        "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "loadavg_1m_at_start": None if load0 is None else round(load0, 2),
        # cores other processes on the machine kept busy meanwhile: torch's OpenMP threads (and the env
        # workers) slow down sharply when the machine is shared, so read the rates with these
        "other_load_cores_during_bc": bc_other, "other_load_cores_during_ppo": ppo_other,
        "targets": TARGETS,
    }
    return finish(out, TARGETS)


if __name__ == "__main__":
    main(sys.argv[1:])
