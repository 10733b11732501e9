"""Reward sanity: R_LLM evaluated along an execution of the plan by the scripted operator."""

from __future__ import annotations

import numpy as np

from maptca.planner.reward import RewardLLM, to_pa_steps
from maptca.planner.schema import PlannerReply
from maptca.sim.env import BimanualEnv, EnvConfig
from maptca.teleop.scripted import ScriptedOperator


def reward_along_execution(task: str, objects: tuple[str, ...], reply: PlannerReply, seed: int = 0) -> dict:
    """Runs the plan's steps with the scripted operator on a randomised scene and records R_LLM at every step.

    Returns ``{"rewards": [...], "pa_success": {step: bool}, "success": all PAs done, "rises": the mean of the
    last tenth of the rewards exceeds that of the first tenth}``.
    """
    steps = to_pa_steps(reply)
    env = BimanualEnv(EnvConfig(task=task, objects=objects, action_mode="task"), plan=steps)
    try:
        reward = RewardLLM(reply, env.model)
        env.reward_fn = reward
        env.reset(seed=seed)
        rewards: list[float] = []
        op = ScriptedOperator(env)
        step = op._step

        def recording_step(targets):
            step(targets)
            rewards.append(reward(env)[0])

        op._step = recording_step
        episode = op.run_steps(steps, record=False)
        r = np.asarray(rewards)
        tenth = max(1, len(r) // 10)
        return {"rewards": r.round(4).tolist(), "pa_success": episode.pa_results,
                "success": bool(episode.success), "rises": bool(r[-tenth:].mean() > r[:tenth].mean()),
                "first": float(r[:tenth].mean()), "last": float(r[-tenth:].mean()), "steps": len(r)}
    finally:
        env.close()
