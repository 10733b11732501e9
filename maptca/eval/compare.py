"""One method's checkpoint evaluated on one scene variant, in the shape the Table II report reads.

Every method is run on the same env, the same seeds and the same randomisation; what differs is the policy and
the plan it acts on (MAP-TCA: the planner's plan for this variant; the baselines: their task's reference plan,
with whatever objects the variant has, since they have no planner to re-plan with).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from maptca.eval.report import method_report
from maptca.eval.rollout import EpisodeTrace, EvalResult, evaluate_policy, trace_episodes
from maptca.planner.schema import PlannerReply
from maptca.policy.runtime import PolicyEnvSpec, va_options
from maptca.train.checkpoint import load_policy


@dataclass(frozen=True)
class MethodCheckpoint:
    """What one method brings to an evaluation: its policy file, its plan, and how it was trained."""

    method: str
    policy_file: Path
    reply: PlannerReply
    trained_on: str   # e.g. "LH_demo of lh1_unseen (MAP synthesised)", shown in the report


def pick_recorded(seeds: Sequence[int], done: np.ndarray, count: int) -> list[int]:
    """Up to `count` seeds to record: failures first (what a user wants to see), then successes."""
    ok = np.asarray(done, bool).all(axis=1)
    failed = [s for s, o in zip(seeds, ok) if not o]
    passed = [s for s, o in zip(seeds, ok) if o]
    picked = failed[:max(count - 1, 1)] if passed else failed[:count]
    picked += passed[:count - len(picked)]
    return picked[:count]


def load_checkpoints(checkpoints: Sequence[MethodCheckpoint], device: str = "cpu") -> list[tuple]:
    """Every method's (policy, meta), all loaded before any episode runs: a corrupted or truncated file fails
    here (`CheckpointError`, naming it)."""
    return [load_policy(c.policy_file, device) for c in checkpoints]


def evaluate_method(ckpt: MethodCheckpoint, policy, meta: dict, partition: str, task: str, objects: tuple[str, ...],
                    seeds: Sequence[int], num_envs: int, num_workers: int | None, record: int = 0,
                    progress: bool = True, cache_dir: str | Path | None = None
                    ) -> tuple[dict, EvalResult, list[EpisodeTrace]]:
    """Evaluates the checkpoint's loaded `policy` on `seeds` (a result kept in `cache_dir` is reused); returns its
    report (`method_report` plus what it was run with), the raw result, and traces of `record` of the episodes
    (failures first)."""
    spec = PolicyEnvSpec(task, tuple(objects), ckpt.reply.model_dump_json(), int(meta["horizon"]),
                         policy.config.max_plan_steps, trained_objects=tuple(meta.get("objects") or ()),
                         **va_options(policy.config))
    result = evaluate_policy(policy, spec, seeds, num_envs=num_envs, num_workers=num_workers, progress=progress,
                             cache_dir=cache_dir)
    report = {**method_report(result.plan_keys, result.done, partition), "method": ckpt.method,
              "trained_on": ckpt.trained_on, "checkpoint": str(ckpt.policy_file), "horizon": spec.horizon,
              "seeds": list(result.seeds), "mean_return": float(np.mean(result.returns)),
              "use_context": bool(policy.config.use_context), "sim_unstable_episodes": result.unstable_episodes()}
    traces = trace_episodes(policy, spec, pick_recorded(result.seeds, result.done, record))
    return report, result, traces
