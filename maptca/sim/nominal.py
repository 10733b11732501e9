"""A scene variant's nominal scene (no randomisation): what the planner reads its Env_d from, and what fixes the
order of the task bodies in the LH datasets' environment state."""

from __future__ import annotations

from maptca.sim.env import BimanualEnv, EnvConfig, Randomization


def planning_scene(task: str, objects: tuple[str, ...] = ()) -> BimanualEnv:
    """The nominal scene (no randomisation) whose Env_d the planner reads."""
    env = BimanualEnv(EnvConfig(task=task, objects=objects, randomization=Randomization(enabled=False)))
    env.reset(seed=0)
    return env


def scene_bodies(task: str, objects: tuple[str, ...] = ()) -> list[str]:
    """The task bodies of a scene variant, in observation order (the LH datasets' environment-state layout)."""
    env = planning_scene(task, objects)
    try:
        return list(env.h.task_bodies)
    finally:
        env.close()
