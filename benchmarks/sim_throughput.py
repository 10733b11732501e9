"""Simulation throughput: raw physics vs. the env's control step vs. the vector env.

Measures, on one task scene at the env's own substeps per control step:
  (a) physics: ``mujoco.mj_step(m, d, nstep=substeps)`` on the env's model/data with constant ctrl,
      in control periods per second;
  (b) single env: ``BimanualEnv.step`` with ``action_mode="task"`` and a small nonzero task-space command
      (both arms +-2 mm in z, alternating, so IK runs every step), in env steps per second;
  (c) vector env: ``VectorEnv`` with ``--envs`` envs on ``--workers`` worker processes, same commands,
      total env steps per second;
  (d) single env again, in the same round right after (c), to see the load drift.
The four are interleaved in rounds and summarised by medians, because these machines are shared and noisy:
compare the ratios, not the absolute rates. The last line is one JSON object.

    python -m benchmarks.sim_throughput [--quick] [--task lh1] [--envs 16] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import mujoco
import numpy as np

from maptca.sim.env import BimanualEnv, EnvConfig
from maptca.sim.tasks import TASKS
from maptca.sim.vector import VectorEnv
from benchmarks.report import finish

TARGETS = {"single_vs_physics": 0.75, "vector_vs_single": 1.7}


def _command(k: int, n: int | None = None) -> np.ndarray:
    """Both arms +-2 mm in z (alternating by step), closure 0; (14,) or (n, 14)."""
    c = np.zeros(14)
    c[2] = c[9] = 0.002 if k % 2 == 0 else -0.002
    return c if n is None else np.tile(c, (n, 1))


def _rate(fn, seconds: float) -> float:
    """Calls fn(k) for about `seconds`; returns calls per second."""
    k, t0 = 0, time.perf_counter()
    while True:
        fn(k)
        k += 1
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return k / dt


def _cpu_seconds(pids: list[int]) -> float | None:
    """User + system CPU seconds of these processes so far (Linux /proc; None elsewhere)."""
    try:
        total = 0
        for pid in pids:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])   # utime, stime (fields 14, 15 of stat)
        return total / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _busy_cpu_seconds() -> float | None:
    """CPU seconds the whole machine has been busy (all processes, all cores; Linux /proc/stat)."""
    try:
        with open("/proc/stat") as f:
            j = [int(x) for x in f.readline().split()[1:]]
        return (sum(j) - j[3] - j[4]) / os.sysconf("SC_CLK_TCK")   # minus idle and iowait
    except (OSError, ValueError, IndexError):
        return None


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short run (< 60 s)")
    ap.add_argument("--task", default="lh1", choices=sorted(TASKS))
    # 8 envs per process: enough to amortise the lockstep exchange, and what a training run here uses
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=None)
    ap.add_argument("--seconds", type=float, default=None, help="per measurement")
    args = ap.parse_args(argv)
    rounds = args.rounds or (3 if args.quick else 6)
    secs = args.seconds or (1.5 if args.quick else 4.0)

    cfg = EnvConfig(task=args.task, action_mode="task")
    env = BimanualEnv(cfg)
    env.reset(seed=0)
    m, d, substeps = env.model, env.data, env.substeps   # (a) steps the env's own model/data; ctrl stays put
    t0 = time.perf_counter()
    venv = VectorEnv(cfg, args.envs, num_workers=args.workers)
    venv.reset(seed=0)
    print(f"[sim_throughput] task={args.task} substeps={substeps} envs={args.envs} workers={args.workers} "
          f"(vector start {time.perf_counter() - t0:.2f} s), {rounds} rounds x 4 x {secs} s", flush=True)

    def physics(k):
        mujoco.mj_step(m, d, nstep=substeps)

    def single(k):
        _, _, te, tr, _ = env.step(_command(k))
        if te or tr:
            env.reset()

    def vector(k):
        venv.step(_command(k, args.envs))

    def vector_rate() -> tuple[float, float | None, float | None]:
        """Total env steps/s; the mean share of one core each worker (this process included) got; and how many cores other processes
        on the machine used meanwhile (the contention that bounds vector_vs_single on a shared machine)."""
        c0, b0, p0, t0 = _cpu_seconds(venv.worker_pids), _busy_cpu_seconds(), time.process_time(), time.perf_counter()
        rate = _rate(vector, secs) * args.envs
        c1, b1, p1, dt = _cpu_seconds(venv.worker_pids), _busy_cpu_seconds(), time.process_time(), \
            time.perf_counter() - t0
        if None in (c0, c1, b0, b1):
            return rate, None, None
        # this process steps one chunk itself, so its CPU time counts as a worker's
        return rate, ((c1 - c0) + (p1 - p0)) / (dt * args.workers), max(0.0, ((b1 - b0) - (c1 - c0) - (p1 - p0)) / dt)

    vector(0)   # warm up the pipes
    res = {"physics": [], "single": [], "vector": [], "single_after": []}
    shares, others = [], []
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    try:
        for r in range(rounds):
            p = _rate(physics, secs)
            s = _rate(single, secs)
            v, share, other = vector_rate()
            if share is not None:
                shares.append(share)
                others.append(other)
            s2 = _rate(single, secs)
            for key, val in zip(res, (p, s, v, s2)):
                res[key].append(val)
            print(f"[sim_throughput] round {r + 1}/{rounds}: physics {p:8.1f}/s  single {s:8.1f}/s  "
                  f"vector {v:8.1f}/s  single(after) {s2:8.1f}/s  "
                  f"single/physics {s / p:.3f}  vector/single {v / ((s + s2) / 2):.3f}"
                  + (f"  worker core share {share:.2f}, other load {other:.2f} cores" if share is not None
                     else ""), flush=True)
    finally:
        venv.close()

    med = {k: statistics.median(v) for k, v in res.items()}
    single_rate = statistics.median(res["single"] + res["single_after"])
    out = {
        "single_vs_physics": round(single_rate / med["physics"], 4),
        "vector_vs_single": round(med["vector"] / single_rate, 4),
        "physics_steps_per_s": round(med["physics"], 1),
        "single_steps_per_s": round(single_rate, 1),
        "single_after_steps_per_s": round(med["single_after"], 1),
        "vector_steps_per_s": round(med["vector"], 1),
        "n_envs": args.envs, "workers": args.workers, "substeps": substeps, "task": args.task,
        "rounds": rounds, "seconds_per_measurement": secs,
        "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "loadavg_1m_at_start": None if load0 is None else round(load0, 2),
        # < ~0.9 means the workers did not get whole cores (other load on the machine): vector_vs_single is
        # then bounded by the machine, not by VectorEnv
        "vector_worker_core_share": round(statistics.median(shares), 3) if shares else None,
        "other_load_cores_during_vector": round(statistics.median(others), 3) if others else None,
        "targets": TARGETS,
    }
    return finish(out, TARGETS)


if __name__ == "__main__":
    main(sys.argv[1:])
