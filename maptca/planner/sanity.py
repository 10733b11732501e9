"""Reward sanity: R_LLM evaluated along an execution of the plan by the scripted operator."""

from __future__ import annotations

import numpy as np

from maptca.planner.reward import RewardLLM, to_pa_steps
from maptca.planner.schema import PlannerReply
from maptca.sim.env import BimanualEnv, EnvConfig
from maptca.teleop.scripted import ScriptedOperator


def reward_rises(rewards: np.ndarray) -> tuple[bool, float, float]:
    """(mean of the last tenth > mean of the first tenth, those two means) of a reward sequence."""
    r = np.asarray(rewards, dtype=float)
    tenth = max(1, len(r) // 10)
    first, last = float(r[:tenth].mean()), float(r[-tenth:].mean())
    return last > first, first, last


def reward_along_execution(task: str, objects: tuple[str, ...], reply: PlannerReply, seed: int = 0) -> dict:
    """Runs the plan's steps with the scripted operator on a randomised scene and records R_LLM at every step.

    Returns ``{"rewards": [...], "pa_success": {step: bool}, "success": all PAs done, "rises": the mean of the
    last tenth of the rewards exceeds that of the first tenth}``.
    """
    steps = to_pa_steps(reply)
    env = BimanualEnv(EnvConfig(task=task, objects=objects, action_mode="task"), plan=steps)
    try:
        env.reward_fn = RewardLLM(reply, env.model)
        env.reset(seed=seed)
        episode = ScriptedOperator(env).run_steps(steps)   # each recorded frame holds the step's reward
        r = np.array([f["reward"] for f in episode.frames])
        rises, first, last = reward_rises(r)
        return {"rewards": r.round(4).tolist(), "pa_success": episode.pa_results, "success": bool(episode.success),
                "rises": rises, "first": first, "last": last, "steps": len(r)}
    finally:
        env.close()
