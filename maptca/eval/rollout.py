"""Closed-loop evaluation of a TCA policy: one episode per seed, many envs in parallel, success of every plan
step counted by the env's own predicates (a step counts once it latched in plan order)."""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from maptca.policy.features import WindowBuffer
from maptca.policy.inference import forward_fixed_rows
from maptca.policy.runtime import PolicyEnvSpec
from maptca.policy.tca import TCAPolicy
from maptca.sim.vector import VectorEnv
from maptca.train.checkpoint import torch_threads

log = logging.getLogger(__name__)


@dataclass
class EvalResult:
    """Per episode (one per seed): which plan steps succeeded, the return and the length."""

    plan_keys: list[str]        # "arm/pa/object", plan order
    seeds: list[int]
    done: np.ndarray            # (episodes, S) bool
    returns: np.ndarray         # (episodes,)
    lengths: np.ndarray         # (episodes,)
    unstable: np.ndarray | None = None   # (episodes,) bool: cut short by an unstable simulation (None: none were)

    def __post_init__(self):
        if self.unstable is None:
            self.unstable = np.zeros(len(self.seeds), bool)

    @property
    def episodes(self) -> int:
        return len(self.seeds)

    def pa_success(self) -> dict[str, float]:
        return {k: float(self.done[:, i].mean()) for i, k in enumerate(self.plan_keys)}

    def average_pa_success(self) -> float:
        """The paper's metric: the mean over the task's PAs of their success rates."""
        return float(self.done.mean())

    def task_success(self) -> float:
        return float(self.done.all(axis=1).mean())

    def unstable_episodes(self) -> int:
        """Episodes MuJoCo cut short with an unstable simulation: they count as run, with the PAs done by then."""
        return int(self.unstable.sum())


def eval_seeds(episodes: int, seed0: int) -> list[int]:
    """The seeds of `episodes` evaluation episodes from `seed0` (every evaluation's and check's episodes)."""
    return list(range(seed0, seed0 + episodes))


@torch.inference_mode()
def evaluate_policy(policy: TCAPolicy, spec: PolicyEnvSpec, seeds: Sequence[int], num_envs: int = 8,
                    num_workers: int | None = None, deterministic: bool = True, progress: bool = True,
                    cache_dir: str | Path | None = None) -> EvalResult:
    """Runs one episode per seed (the Gaussian's mean when `deterministic`), `num_envs` at a time.

    With `cache_dir`, a result stored there for the same policy, spec, seeds and code (`maptca.eval.cache`)
    is returned without running anything, and a new result is stored."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("evaluate_policy needs at least one seed")
    if num_envs < 1:
        raise ValueError(f"evaluate_policy: num_envs must be >= 1; got {num_envs}")
    policy.eval()
    key = None
    if cache_dir is not None:
        from maptca.eval.cache import evaluation_key, load_result, store_result   # the cache imports EvalResult

        key = evaluation_key(policy, spec, seeds, deterministic)
        if (hit := load_result(cache_dir, key)) is not None:
            log.info("evaluation of %d seeds from the cache (%s)", len(seeds), key)
            return hit
    device = next(policy.parameters()).device
    gen = torch.Generator().manual_seed(0)
    with torch_threads(1):   # the other core steps the worker's envs
        result = _run(policy, spec, seeds, num_envs, num_workers, deterministic, progress, device, gen)
    if key is not None:
        store_result(cache_dir, key, result)
    return result


def env_actions(policy: TCAPolicy, va: np.ndarray, progress: np.ndarray, r_now: np.ndarray, device,
                deterministic: bool = True, gen: torch.Generator | None = None) -> np.ndarray:
    """(N, A) env actions for N envs' windows: the Gaussian's mean, or a sample of it (from `gen`); every closed
    loop's policy call (the evaluation, its recordings, DAgger's rollouts)."""
    mean, _ = forward_fixed_rows(policy, torch.tensor(va, device=device), torch.tensor(progress, device=device),
                                 torch.tensor(r_now, device=device))   # an env's action: not its neighbours'
    action = mean if deterministic else mean + policy.log_std.exp() * torch.randn(mean.shape, generator=gen).to(device)
    return policy.env_action(action).cpu().numpy().astype(np.float64)


def _run(policy, spec, seeds, num_envs, num_workers, deterministic, progress, device, gen) -> EvalResult:
    # as few rounds as num_envs allows, split evenly: 25 seeds on 8 envs run 4 rounds of 7, not 3 of 8 and a
    # round of 8 envs (a full horizon of physics) for the last seed
    rounds = math.ceil(len(seeds) / num_envs)
    n = math.ceil(len(seeds) / rounds)
    num_workers = None if num_workers is None else min(num_workers, n)
    done_rows, returns, lengths, unstable, keys = [], [], [], [], None
    with VectorEnv(spec, n, num_workers) as venv:
        batches = range(0, len(seeds), n)
        for b in tqdm(batches, desc="evaluation", leave=False, disable=not progress):
            batch = seeds[b:b + n]
            padded = batch + [max(seeds) + 1 + i for i in range(n - len(batch))]   # spare envs: ignored
            obs, infos = venv.reset(seed=padded)
            keys = keys or list(infos[0]["pa_done"])
            win = WindowBuffer(obs["va"], policy.config.window)
            finished = np.zeros(n, bool)
            ret, length = np.zeros(n), np.zeros(n, int)
            final: dict[int, dict] = {}   # env -> the info of its episode's last step
            va = win.buf
            while not finished[:len(batch)].all():
                action = env_actions(policy, va, obs["progress"], obs["r_now"][:, 0], device, deterministic, gen)
                obs, reward, term, trunc, infos = venv.step(action)
                ended = term | trunc
                live = ~finished
                ret[live] += reward[live]
                length[live] += 1
                for i in np.flatnonzero(ended & live):
                    final[i] = infos[i]["final_info"]
                    finished[i] = True
                va = win.push(obs["va"], ended)
            for i in range(len(batch)):
                done_rows.append([bool(final[i]["pa_done"][k]) for k in keys])
                returns.append(ret[i])
                lengths.append(length[i])
                unstable.append(bool(final[i].get("sim_unstable", False)))
    return EvalResult(keys, seeds, np.array(done_rows, bool), np.array(returns), np.array(lengths),
                      np.array(unstable, bool))


@dataclass
class EpisodeTrace:
    """One evaluation episode step by step, for a recording: what the robot did and how the plan went."""

    task: str
    seed: int
    plan_keys: list[str]
    bodies: list[str]           # the task's bodies, in `body_pos` order
    qpos: np.ndarray            # (T, 44) robot joints
    body_pos: np.ndarray        # (T, B, 3)
    active: list[dict[str, str | None]]   # per step: arm -> the plan step it is on (None: done or waiting)
    done: np.ndarray            # (T, S) bool: which plan steps had succeeded by then
    reward: np.ndarray          # (T,)


@torch.inference_mode()
def trace_episodes(policy: TCAPolicy, spec: PolicyEnvSpec, seeds: Sequence[int], deterministic: bool = True
                   ) -> list[EpisodeTrace]:
    """Runs one episode per seed in this process (as `evaluate_policy` does, same seeds and actions) and keeps
    their traces. The episodes step in lockstep with one batched policy call per step: a recording of three
    episodes costs about one policy call per step instead of three."""
    seeds = [int(s) for s in seeds]
    policy.eval()
    device = next(policy.parameters()).device
    envs = [spec() for _ in seeds]
    try:
        obs, keys, wins = [], None, []
        for env, seed in zip(envs, seeds):
            o, info = env.reset(seed=seed)
            keys = keys or list(info["pa_done"])
            obs.append(o)
            wins.append(WindowBuffer(o["va"][None], policy.config.window))
        frames: list[list] = [[] for _ in seeds]
        live = list(range(len(seeds)))
        gen = torch.Generator().manual_seed(0)
        while live:
            actions = env_actions(policy, np.concatenate([wins[i].buf for i in live]),
                                  np.stack([obs[i]["progress"] for i in live]),
                                  np.stack([obs[i]["r_now"][0] for i in live]), device, deterministic, gen)
            still = []
            for i, action in zip(live, actions):
                obs[i], reward, term, trunc, info = envs[i].step(action)
                inner = envs[i].env
                d = inner.data
                frames[i].append((d.qpos[inner.h.robot.qpos].copy(),
                                  np.stack([d.xpos[inner.h.body_id[b]] for b in inner.h.task_bodies]),
                                  {arm: (s.key if (s := inner.active_step(arm)) is not None else None)
                                   for arm in ("left", "right")},
                                  np.array([info["pa_done"][k] for k in keys]), float(reward)))
                if not (term or trunc):
                    wins[i].push(obs[i]["va"][None], np.zeros(1, bool))
                    still.append(i)
            live = still
        return [EpisodeTrace(spec.task, seed, keys, list(env.env.h.task_bodies),
                             np.stack([f[0] for f in fr]), np.stack([f[1] for f in fr]), [f[2] for f in fr],
                             np.stack([f[3] for f in fr]), np.array([f[4] for f in fr]))
                for seed, env, fr in zip(seeds, envs, frames)]
    finally:
        for env in envs:
            env.close()


def paired_gain(base: EvalResult, other: EvalResult) -> tuple[float, float]:
    """`other`'s average PA success minus `base`'s on the same scenes, and the standard error of that difference
    from the per-scene differences (both policies met the same scenes, so the scenes' own difficulty cancels;
    0 with one scene)."""
    if base.seeds != other.seeds or base.plan_keys != other.plan_keys:
        raise ValueError(f"paired_gain needs two results on the same scenes and plan; got seeds {base.seeds[:3]}... "
                         f"and {other.seeds[:3]}...")
    diff = other.done.mean(1) - base.done.mean(1)
    se = float(diff.std(ddof=1) / np.sqrt(len(diff))) if len(diff) > 1 else 0.0
    return float(diff.mean()), se


def best_on_validation(policies: Sequence[TCAPolicy], spec: PolicyEnvSpec, seeds: Sequence[int], num_envs: int = 8,
                       num_workers: int | None = None, cache_dir: str | Path | None = None) -> tuple[int, list[float]]:
    """The index of the policy with the highest average PA success on the validation `seeds` (the earliest of a
    tie), and every policy's score."""
    scores = [evaluate_policy(p, spec, seeds, num_envs=num_envs, num_workers=num_workers, progress=False,
                              cache_dir=cache_dir).average_pa_success() for p in policies]
    return int(np.argmax(scores)), scores
