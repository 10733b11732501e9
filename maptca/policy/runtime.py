"""The policy's env: a `BimanualEnv` on the planned LH task with R_LLM as its reward, observing what the TCA
policy reads (VA frame, plan progress, R_LLM(o_t)). Picklable through `PolicyEnvSpec`, so `VectorEnv` builds
one per worker process.

The action is per arm a target pose and a closure (`maptca.policy.action`), sent as the task-space command
that moves the layer's target there. As on the teleoperation device
that recorded the demos, the closure drives a hand preset selected by the PA the arm is on (the object's grasp
synergy, the pull hook, the pushing fist: `ScriptedOperator.pa_preset`); the env switches it when an arm's
next plan step becomes active, so the policy decides where the hand goes and when it closes, as the operator
did, and the demos' closures mean the same posture at run time."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from maptca.planner.reward import RewardLLM, to_pa_steps
from maptca.policy.action import ACTION_DIM, command_from_action
from maptca.planner.schema import PlannerReply
from maptca.policy.features import (PhaseClock, VAFeatures, pad_progress, push_rows, pushed_bodies,
                                    gentle_release_rows, release_containers, unoriented_bodies)
from maptca.sim.env import BimanualEnv, EnvConfig
from maptca.sim.robot import ARMS
from maptca.sim.tasks import TASKS
from maptca.teleop.scripted import ScriptedOperator


@dataclass(frozen=True)
class PolicyEnvSpec:
    """Everything that defines the policy's env.

    Attributes:
        task, objects: the scene variant (objects: catalogue names in slot order; () = the task's own).
        reply_json: the validated planner reply (plan and reward spec) as JSON.
        horizon: steps per episode before truncation (also the time scale of the VA frame).
        max_plan_steps: plan progress rows (padded).
        robot_state: the VA frame includes the robot's joints and hand poses (`VAFeatures`).
        push_hands: the VA frame includes each arm's hand position while it is on a push (`VAFeatures`).
        hide_pushed: the VA frame hides what a free push moves while it pushes (`pushed_bodies`).
        release_hands: the containers on whose releases the VA frame includes the releasing arm's hand closure
            (`TCAConfig.release_hands`, `VAFeatures`).
        trained_objects: the objects of the scene the policy was trained on, which decide whose orientation its
            VA frame leaves out (`unoriented_bodies`); () = `objects`. A seen task's policy evaluated on unseen
            objects reads the frame it was trained on: lh1's policy, trained on spheres, sees no orientation
            for the ellipsoids that replace them either.
    """

    task: str
    objects: tuple[str, ...]
    reply_json: str
    horizon: int
    max_plan_steps: int
    robot_state: bool = False
    push_hands: bool = False
    hide_pushed: bool = False
    trained_objects: tuple[str, ...] = ()
    release_hands: tuple[str, ...] = ()

    def __post_init__(self):
        if self.horizon < 1:
            raise ValueError(f"PolicyEnvSpec.horizon must be >= 1; got {self.horizon}")
        object.__setattr__(self, "release_hands", release_containers("PolicyEnvSpec.release_hands",
                                                                     self.release_hands))

    def resolved(self) -> "PolicyEnvSpec":
        """The same env with its defaults spelled out (objects: the task's own; trained_objects: objects), so
        that two specs of one env are equal: the training check's spec and ``eval_report``'s must give the
        evaluation cache one key."""
        objects = TASKS[self.task].scene_objects(self.objects)
        return dataclasses.replace(self, objects=objects, trained_objects=self.trained_objects or objects)

    def with_va(self, config) -> "PolicyEnvSpec":
        """The same env observed as the policy of `config` (its `TCAConfig`) was trained to see it."""
        return dataclasses.replace(self, **va_options(config))

    def __call__(self) -> "PolicyEnv":   # a zero-argument env factory for VectorEnv
        return PolicyEnv(self)


def va_options(config) -> dict:
    """The VA options a policy was trained with (its `TCAConfig`), as the `PolicyEnvSpec` fields that run it."""
    return {"push_hands": config.push_hands, "hide_pushed": config.hide_pushed,
            "release_hands": config.release_hands}


class PolicyEnv(gym.Env):
    """Observations: ``va`` (F,), ``progress`` (max_plan_steps, 3), ``r_now`` (1,), and ``hands`` (2, 3), each
    hand's grasp-site position, which the policy does not read (the DAgger oracle does: where an object sits in
    the hand, `maptca.train.oracle.Placement`); reward R_LLM; ``info``
    keeps only ``pa_done`` and, on the step where MuJoCo reported an unstable simulation (the episode is cut
    there, `BimanualEnv.step`), ``sim_unstable`` (small, as it crosses process pipes every step)."""

    def __init__(self, spec: PolicyEnvSpec):
        reply = PlannerReply.model_validate_json(spec.reply_json)
        self.spec_ = spec
        self.env = BimanualEnv(EnvConfig(task=spec.task, objects=spec.objects, action_mode="task",
                                         max_steps=spec.horizon), plan=to_pa_steps(reply))
        self.reward = self.env.reward_fn = RewardLLM(reply, self.env.model)
        self.device = ScriptedOperator(self.env)   # only its per-PA hand presets are used
        self._active: dict[str, str | None] = {}
        bodies = self.env.h.task_bodies
        self.va = VAFeatures(spec.task, len(bodies), spec.horizon, spec.robot_state,
                             unoriented_bodies(bodies, spec.resolved().trained_objects),
                             push_rows(self.env.plan) if spec.push_hands else None,
                             pushed_bodies(self.env.plan, bodies) if spec.hide_pushed else None,
                             gentle_release_rows(self.env.plan, spec.release_hands) if spec.release_hands else None)
        self.clock = PhaseClock([s.arm for s in self.env.plan])
        self.observation_space = gym.spaces.Dict({
            "va": gym.spaces.Box(-np.inf, np.inf, (self.va.dim,), np.float32),
            "progress": gym.spaces.Box(-np.inf, np.inf, (spec.max_plan_steps, 3), np.float32),
            "r_now": gym.spaces.Box(-np.inf, np.inf, (1,), np.float32),
            "hands": gym.spaces.Box(-np.inf, np.inf, (len(ARMS), 3), np.float32),
        })
        self._grasp_sites = [self.env.h.site_id[f"{arm}_grasp"] for arm in ARMS]
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (ACTION_DIM,), np.float64)

    def _apply_presets(self) -> None:
        """Selects the hand preset of each arm's active step when it changes."""
        for arm in ARMS:
            step = self.env.active_step(arm)
            if step is not None and step.key != self._active.get(arm):
                self.device.pa_preset(step)
                self._active[arm] = step.key

    def _observe(self, o: dict) -> dict:
        self._apply_presets()
        e = self.env
        progress = self.reward.progress(e.data, e.pa_done)
        r_now = self.reward.evaluate(e.data, e.pa_done)[0]
        return {"va": self.va.frame(o["state"], o["environment_state"], e.steps, self.clock.update(progress),
                                     progress),
                "progress": pad_progress(progress, self.spec_.max_plan_steps),
                "r_now": np.array([r_now], np.float32),
                "hands": e.data.site_xpos[self._grasp_sites].astype(np.float32)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        o, _ = self.env.reset(seed=seed)
        self._active = {}
        self.clock.reset()
        return self._observe(o), {"pa_done": dict(self.env.pa_done)}

    def step(self, action):
        a = np.asarray(action, dtype=float)
        if a.shape != (ACTION_DIM,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be {ACTION_DIM} finite numbers; got shape {a.shape}: {a!r:.120}")
        o, r, terminated, truncated, info = self.env.step(command_from_action(a, self.env.layer))
        out = {"pa_done": info["pa_done"]}
        if info.get("sim_unstable"):
            out["sim_unstable"] = True
        return self._observe(o), r, terminated, truncated, out

    def close(self):
        self.env.close()
