"""The bimanual simulation environment (gymnasium API) for one LH task scene.

Observation (the paper's VA): ``state`` = the 44 joint positions then the 44 joint velocities (88,);
``environment_state`` = the 6-DoF pose (position, quaternion w-x-y-z) of every task object (7 * n,).
Action: the 44 joint position targets (``action_mode="joint"``), or the 14-number task-space command of
`maptca.sim.task_space` (``action_mode="task"``).
``info``: ``pa_done`` (each reference-plan PA, latched once its predicate is true in plan order, i.e. after
the arm's earlier steps and the steps it waits for), ``pa_success`` (the predicates evaluated this step: those
of the steps that are ready and not yet done),
``reward_terms`` (named terms of the reward function, if any); ``sim_unstable`` (True on the step where MuJoCo
met a NaN, Inf or huge state and reset it: the episode is truncated there, with no reward and nothing latched).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import gymnasium as gym
import mujoco
import numpy as np

from maptca.sim.handles import SceneHandles
from maptca.sim.objects import get_object
from maptca.sim.plans import PAStep, reference_plan
from maptca.sim.predicates import Predicates
from maptca.sim.robot import NUM_ACTUATORS, home_qpos
from maptca.sim.scene import compile_scene
from maptca.sim.task_space import CMD_DIM, TaskSpaceLayer
from maptca.sim.targets import TARGETS
from maptca.sim.tasks import TASKS, check_task

UNSTABLE_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                     mujoco.mjtWarning.mjWARN_BADQACC)
DRAWER_START = 0.20   # LH#2 starts with the drawer open (m of travel; full-extension slides)


@dataclass(frozen=True)
class Randomization:
    """Domain randomisation as in the paper: object poses, friction, mass, actuation delay."""

    enabled: bool = True
    object_xy: float = 0.02             # m, uniform +- per object
    object_yaw: float = 0.3             # rad, uniform +- (slot objects)
    friction: tuple[float, float] = (0.85, 1.15)   # scale of object sliding friction
    mass: tuple[float, float] = (0.85, 1.15)       # scale of object mass
    delay_substeps: tuple[int, int] = (0, 3)       # new targets reach the motors after this many physics steps

    def __post_init__(self):
        for name in ("friction", "mass"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"Randomization.{name} must be 0 < low <= high; got {(lo, hi)}")
        lo, hi = self.delay_substeps
        if not 0 <= lo <= hi:
            raise ValueError(f"Randomization.delay_substeps must be 0 <= low <= high; got {(lo, hi)}")


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines one environment."""

    task: str = "lh1"
    objects: tuple[str, ...] = ()       # catalogue objects for the task's slots; () = the task's defaults
    control_dt: float = 0.04            # s per env step (25 Hz)
    max_steps: int = 1500
    action_mode: str = "joint"          # "joint" or "task"
    randomization: Randomization = field(default_factory=Randomization)
    track_pa: bool = True               # evaluate the reference plan's predicates every step
    drawer_start: float = DRAWER_START  # LH#2: drawer opening at reset (m; 0 = closed, for pull demonstrations)

    def __post_init__(self):
        check_task(self.task)
        for o in self.objects:
            get_object(o)
        if self.action_mode not in ("joint", "task"):
            raise ValueError(f"EnvConfig.action_mode must be 'joint' or 'task'; got {self.action_mode!r}")
        if self.control_dt <= 0:
            raise ValueError(f"EnvConfig.control_dt must be > 0; got {self.control_dt}")
        if self.drawer_start < 0:
            raise ValueError(f"EnvConfig.drawer_start must be >= 0 m; got {self.drawer_start}")


RewardFn = Callable[["BimanualEnv"], tuple[float, dict[str, float]]]


class BimanualEnv(gym.Env):
    """Two UR3 arms with Allegro-like hands in one LH task scene."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, config: EnvConfig | None = None, reward_fn: RewardFn | None = None,
                 plan: tuple[PAStep, ...] | None = None, **overrides):
        """`plan`: the PA steps that ``info`` tracks and that end the episode when all are done (default: the
        task's reference plan; a planner's plan for policies trained on it)."""
        config = replace(config or EnvConfig(), **overrides) if overrides else (config or EnvConfig())
        self.config = config
        self.spec_task = TASKS[config.task]
        self.objects = self.spec_task.scene_objects(config.objects)
        self.model = compile_scene(config.task, self.objects)
        self.data = mujoco.MjData(self.model)
        self.h = SceneHandles.from_model(self.model)
        if self.h.drawer_qpos >= 0:
            travel = float(self.model.jnt_range[self.model.joint("drawer_slide").id][1])
            if config.drawer_start > travel:
                raise ValueError(f"EnvConfig.drawer_start must be within the drawer's travel [0, {travel}] m; "
                                 f"got {config.drawer_start}")
        self.pred = Predicates(self.model, self.data, self.h)
        self.layer = TaskSpaceLayer(self.model)
        self.plan: tuple[PAStep, ...] = tuple(plan) if plan is not None else reference_plan(config.task)
        self._waits_for: dict[str, tuple[str, ...]] = {}   # step key -> keys that must be done first
        last: dict[str, str] = {}
        for s in self.plan:
            self._waits_for[s.key] = s.after + ((last[s.arm],) if s.arm in last else ())
            last[s.arm] = s.key
        self.reward_fn = reward_fn
        self.substeps = max(1, int(round(config.control_dt / self.model.opt.timestep)))
        self._nominal_friction = self.model.geom_friction.copy()
        self._nominal_mass = self.model.body_mass.copy()
        self._nominal_inertia = self.model.body_inertia.copy()
        lo = self.model.actuator_ctrlrange[self.h.robot.actuator, 0]
        hi = self.model.actuator_ctrlrange[self.h.robot.actuator, 1]
        n_obj = len(self.h.task_bodies)
        self.observation_space = gym.spaces.Dict({
            "state": gym.spaces.Box(-np.inf, np.inf, (2 * NUM_ACTUATORS,), np.float64),
            "environment_state": gym.spaces.Box(-np.inf, np.inf, (7 * n_obj,), np.float64),
        })
        if config.action_mode == "joint":
            self.action_space = gym.spaces.Box(lo, hi, (NUM_ACTUATORS,), np.float64)
        else:
            self.action_space = gym.spaces.Box(-1.0, 1.0, (CMD_DIM,), np.float64)
        self.delay = 0
        self.steps = 0
        self.pa_done: dict[str, bool] = {}
        self._renderer = None

    # --- gymnasium API ---------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        m, d, rng, rz = self.model, self.data, self.np_random, self.config.randomization
        mujoco.mj_resetData(m, d)
        q = home_qpos()
        d.qpos[self.h.robot.qpos] = q
        d.ctrl[self.h.robot.actuator] = q
        m.geom_friction[:] = self._nominal_friction
        m.body_mass[:] = self._nominal_mass
        m.body_inertia[:] = self._nominal_inertia
        self.delay = 0
        if self.h.drawer_qpos >= 0:
            d.qpos[self.h.drawer_qpos] = self.config.drawer_start
        if rz.enabled:
            for body, adr in self.h.free_qpos.items():
                slot = body.startswith("obj_")
                d.qpos[adr:adr + 2] += rng.uniform(-rz.object_xy, rz.object_xy, 2) * (1.0 if slot else 0.5)
                yaw = rng.uniform(-rz.object_yaw, rz.object_yaw) if slot else 0.0
                d.qpos[adr + 3:adr + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
                bid = self.h.body_id[body]
                s = rng.uniform(*rz.mass)
                m.body_mass[bid] = self._nominal_mass[bid] * s
                m.body_inertia[bid] = self._nominal_inertia[bid] * s
                for g in self.h.body_geoms[body]:
                    m.geom_friction[g, 0] = self._nominal_friction[g, 0] * rng.uniform(*rz.friction)
            self.delay = int(rng.integers(rz.delay_substeps[0], rz.delay_substeps[1] + 1))
        mujoco.mj_forward(m, d)
        # let objects settle onto the table before the episode starts
        mujoco.mj_step(m, d, nstep=50)
        self.layer.reset(q)
        self.pred.record_rest()
        self.pred.refresh()
        self.steps = 0
        self.pa_done = {s.key: False for s in self.plan}
        return self._obs(), self._info({})

    def step(self, action):
        a = self._check_action(action)
        if self.config.action_mode == "task":
            a = self.layer.command(a)
        self.apply_joint_targets(a)   # MuJoCo clamps the targets to the actuators' ctrlrange
        self.steps += 1
        if self.sim_unstable():
            # MuJoCo has reset the state to the model's defaults mid-episode: nothing after this is the episode's
            # own, so it ends here (truncated, no reward, no PA latched on the reset scene)
            return self._obs(), 0.0, False, True, {**self._info({}, latch=False), "sim_unstable": True}
        self.pred.refresh()           # predicates (rewards, PA tracking, the operator's checks) see this state
        reward, terms = (0.0, {}) if self.reward_fn is None else self.reward_fn(self)
        info = self._info(terms)
        terminated = bool(self.pa_done) and all(self.pa_done.values())
        truncated = self.steps >= self.config.max_steps
        return self._obs(), float(reward), terminated, truncated, info

    def sim_unstable(self) -> bool:
        """Whether MuJoCo met a NaN, Inf or huge qpos, qvel or qacc since the reset (it then resets the state to
        the model's defaults and carries on, keeping only these warning counts)."""
        return any(self.data.warning[w].number for w in UNSTABLE_WARNINGS)

    def apply_joint_targets(self, targets: np.ndarray) -> None:
        """Advances one control period with new joint targets (after the actuation delay)."""
        m, d = self.model, self.data
        if self.delay:
            mujoco.mj_step(m, d, nstep=self.delay)
        d.ctrl[self.h.robot.actuator] = targets
        mujoco.mj_step(m, d, nstep=self.substeps - self.delay)

    def render(self, camera: str = "front", width: int = 320, height: int = 240) -> np.ndarray:
        if self._renderer is None or (self._renderer.width, self._renderer.height) != (width, height):
            self._renderer = mujoco.Renderer(self.model, height, width)
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def active_step(self, arm: str) -> PAStep | None:
        """The plan step `arm` is on: its first step not yet done, if the steps it waits for are done."""
        step = next((s for s in self.plan if s.arm == arm and not self.pa_done.get(s.key, False)), None)
        if step is None or not all(self.pa_done.get(k, False) for k in self._waits_for[step.key]):
            return None
        return step

    # --- observation and info ----------------------------------------------------------------------------
    def _obs(self) -> dict[str, np.ndarray]:
        d, r = self.data, self.h.robot
        state = np.concatenate([d.qpos[r.qpos], d.qvel[r.dof]])
        ids = [self.h.body_id[b] for b in self.h.task_bodies]
        env_state = np.concatenate([d.xpos[ids], d.xquat[ids]], axis=1).reshape(-1)
        return {"state": state, "environment_state": env_state}

    def _info(self, terms: dict[str, float], latch: bool = True) -> dict:
        """`latch`: evaluate the ready steps' predicates (False: report what is done, evaluate nothing)."""
        info = {"reward_terms": terms, "delay_substeps": self.delay}
        if self.config.track_pa:
            # a step latches as done only in plan order (after its arm's previous step and its `after` steps), so
            # only the steps that are ready and not yet done are evaluated: the frontier of the plan
            now: dict[str, bool] = {}
            for s in self.plan if latch else ():
                if self.pa_done[s.key] or not all(self.pa_done[k] for k in self._waits_for[s.key]):
                    continue
                now[s.key] = self.pred.check(s.pa, s.arm, s.body, s.target)
                if now[s.key]:
                    self.pa_done[s.key] = True
            info["pa_success"] = now
            info["pa_done"] = dict(self.pa_done)
        return info

    def _check_action(self, action) -> np.ndarray:
        dim = self.action_space.shape[0]
        try:
            a = np.asarray(action, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"action must be a numeric array of shape ({dim},); got {action!r:.80}") from None
        if a.shape != (dim,):
            raise ValueError(f"action must have shape ({dim},) for action_mode={self.config.action_mode!r}; "
                             f"got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            bad = np.flatnonzero(~np.isfinite(a)).tolist()
            raise ValueError(f"action has non-finite entries at indices {bad[:10]}: {a[bad[:10]].tolist()}")
        return a

    # --- the scene descriptor (Env_d) --------------------------------------------------------------------
    def scene_descriptor(self) -> dict:
        """Env_d: the structured description of the scene the planner reads."""
        d = self.data
        objects = []
        slot_names = dict(zip(("obj_a", "obj_b"), self.objects))
        for b in self.h.task_bodies:
            bid = self.h.body_id[b]
            entry = {"body": b, "name": slot_names.get(b, b), "position": d.xpos[bid].round(4).tolist(),
                     "quaternion": d.xquat[bid].round(4).tolist()}
            if b == "drawer":
                entry["opening"] = round(float(d.qpos[self.h.drawer_qpos]), 4)   # m of slide travel
            if b in slot_names:
                o = get_object(slot_names[b])
                entry.update(kind=o.kind, shape=o.shape, half_extents=list(o.half_extents), mass=o.mass)
            objects.append(entry)
        targets = {}
        for t in TARGETS:   # every target region this scene has (not only those of the reference plan)
            try:
                r = self.pred.region(t)
            except ValueError:
                continue
            targets[t] = {"centre": r.centre.round(4).tolist(), "radius": r.radius,
                          "half_extents": r.half, "floor": r.floor, "top": r.top}
        return {"task": self.config.task, "request": self.spec_task.request, "objects": objects,
                "targets": targets, "fixtures": list(self.spec_task.fixtures),
                "robot": {"arms": ["left", "right"], "dof": NUM_ACTUATORS, "table_height": self.h.table_z}}
