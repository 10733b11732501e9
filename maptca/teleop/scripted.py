"""The scripted operator: the automated stand-in for the paper's human teleoperator.

It drives the same device interface a person would (per arm a task-space delta and a hand-closure trigger,
with a grasp-type preset per object), through the env's task-space layer, and records every control step.
Each primitive action is a *skill*: a generator that reads the live scene and yields, per control step, the
arm's desired site pose and trigger value. Skills are closed-loop where it matters (a move corrects for how
the object actually sits in the hand; a pour servoes the spout over the cup).

Whole LH tasks run the reference plans of `maptca.sim.plans`, both arms at once, each arm starting a step only
when the steps it waits for are finished.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Iterator, NamedTuple

import mujoco
import numpy as np

from maptca.sim.env import BimanualEnv
from maptca.sim.geometry import mat_to_quat, palm_down_quat, quat_to_mat, slerp, tilt_of, yaw_of
from maptca.sim.objects import ObjectSpec, get_object
from maptca.sim.plans import PAStep, reference_plan
from maptca.sim.predicates import REST_SPEED
from maptca.sim.robot import ARMS, HAND_CLOSED, HAND_OPEN, HOME_ARM, check_arm
from maptca.sim.targets import MOVABLE_CONTAINERS, POUR_HEIGHT
from maptca.sim.task_space import CMD_PER_ARM
from maptca.teleop.grasp import GraspPlan, plan_grasp, thumb_joints_for

Target = tuple[np.ndarray, np.ndarray, float]   # site position, orientation, trigger closure
CARRY_CLEARANCE = 0.03   # m above a target's rim (or a drawer's front) while carrying
RELEASE_DROP = 0.03      # m: objects are let go this far above the container floor (fingers stay clear of it)
SPEED = 0.012            # m per control step in free motion (0.3 m/s)
CARRY_SPEED = 0.008      # m per control step with an object in the hand (0.2 m/s)
PRE_SYNERGY = np.array([0.0, 1 / 3, 2 / 3, 1.0])
POUR_ROLL = np.deg2rad(70)
POUR_ROLL_MAX = np.deg2rad(100)   # the most the hand rolls to make up for the kettle turning in the grip
PULL_HOOK = (-0.085, -0.03)  # grasp site relative to the drawer handle (dx, dz) when hooking it
PULL_HOOK_CLOSURE = 0.6     # how far the hooking fingers curl (fraction of the power grasp)
PUSH_TOL = 0.015        # m: a held object slid into a zone is re-aimed until it is this close to the centre
POUR_TIP_ABOVE = 0.06   # m: the spout tip is servoed this far above the cup's mouth


class Handle(NamedTuple):
    """A body grasped by its handle bar (site "{body}_handle"), planned like a thin box."""

    half: tuple[float, float, float]   # the bar's half extents (m)
    below: float | None                # how far below the site the thumb may reach (None: to the table)
    thumb_back: float                  # how much further behind the bar's near side the thumb waits (m)


# Where a free bar's thumb waits, its middle link struck the handle on the way down in nearly every scripted grasp
# (the cup's in 12 of 12 scenes, the kettle's in 11), tilting the cup by 23-27 degrees and the kettle by 9-14 before
# the fingers closed. Set back (the cup's 2.5 cm; the kettle's 4, as at 2.5 its tip still landed on the bar) they
# struck in none, the kettle's thumb touching only its lid at the bottom, and every grasp and lift succeeded
# (docs/experiments.md, "lh3's grasps").
HANDLES = {"kettle": Handle((0.011, 0.045, 0.011), 0.055, 0.04), "cup": Handle((0.007, 0.02, 0.016), None, 0.025)}

# per-arm drop point in shared containers: (dx, dy toward the arm's own side) from the centre, m
DROP_OFFSETS = {"bowl": (0.0, 0.035), "drawer": (0.0, 0.06), "tray": (-0.01, 0.055)}


@dataclass
class Episode:
    """One recorded demonstration: frames and per-PA outcomes."""

    task: str
    frames: list[dict] = field(default_factory=list)
    pa_results: dict[str, bool] = field(default_factory=dict)   # step key -> success at the skill's end
    pa_spans: dict[str, tuple[int, int]] = field(default_factory=dict)   # step key -> (first, last) frame
    steps: tuple[PAStep, ...] = ()   # the plan steps this episode ran

    @property
    def success(self) -> bool:
        return bool(self.pa_results) and all(self.pa_results.values())


class ScriptedOperator:
    """Performs PAs and whole LH tasks on a `BimanualEnv` created with ``action_mode="task"``."""

    def __init__(self, env: BimanualEnv, frame_extras: Callable[[], dict] | None = None):
        """`frame_extras`, if given, is called before every control step; its dict is added to the frame
        recorded for that step (e.g. a camera image of the state the action was chosen in)."""
        if env.config.action_mode != "task":
            raise ValueError("the scripted operator drives the task-space layer: create the env with "
                             f"action_mode='task' (got {env.config.action_mode!r})")
        self.env = env
        self.layer = env.layer
        self.trigger = {arm: 0.0 for arm in ARMS}
        self.episode: Episode | None = None
        self.slot_objects = dict(zip(("obj_a", "obj_b"), env.objects))
        self.pour_yaw: dict[str, float] = {}   # arm -> hand heading while it is tilted in a pour
        self._last_obs = env._obs()
        self.frame_extras = frame_extras

    # --- scene queries -----------------------------------------------------------------------------------
    def _pos(self, body: str) -> np.ndarray:
        return self.env.pred.pos(body).copy()

    def _site(self, arm: str) -> np.ndarray:
        return self.env.data.site_xpos[self.env.h.site_id[f"{arm}_grasp"]].copy()

    def _spec(self, body: str) -> ObjectSpec:
        if body in self.slot_objects:
            return get_object(self.slot_objects[body])
        raise ValueError(f"no grasp preset for {body!r}")

    # --- the device: one control step --------------------------------------------------------------------
    def _step(self, targets: dict[str, Target]) -> None:
        cmd = np.zeros(2 * CMD_PER_ARM)
        for k, arm in enumerate(ARMS):
            pos, quat, closure = targets[arm]
            c = cmd[k * CMD_PER_ARM:(k + 1) * CMD_PER_ARM]
            c[:3] = pos - self.layer.pos[arm]
            # rotation delta (world axis-angle) from the layer's current target orientation
            qerr = np.zeros(4)
            qneg = np.zeros(4)
            mujoco.mju_negQuat(qneg, self.layer.quat[arm])
            mujoco.mju_mulQuat(qerr, quat, qneg)
            rv = np.zeros(3)
            mujoco.mju_quat2Vel(rv, qerr, 1.0)
            c[3:6] = rv
            c[6] = closure
        obs_before = self._last_obs
        extras = self.frame_extras() if self.frame_extras is not None and self.episode is not None else {}
        obs, reward, _, _, info = self.env.step(cmd)
        self._last_obs = obs
        if self.episode is not None:
            self.episode.frames.append({
                "state": obs_before["state"], "environment_state": obs_before["environment_state"],
                "action": self.layer.joints.copy(), "command": cmd, "pa_success": info.get("pa_success", {}),
                "reward": reward, "reward_terms": info.get("reward_terms", {}),
                **extras,
            })

    # --- motion primitives (generators yielding one arm's target per step) -------------------------------
    def _line(self, arm: str, goal: np.ndarray, quat: np.ndarray, closure: tuple[float, float] | float,
              speed: float = SPEED, min_steps: int = 3) -> Iterator[Target]:
        start = self.layer.pos[arm].copy()
        q0 = self.layer.quat[arm].copy()
        c0, c1 = (closure, closure) if np.isscalar(closure) else closure
        dist = float(np.linalg.norm(goal - start))
        ang = 2 * np.arccos(min(1.0, abs(float(np.dot(q0, quat)))))
        n = max(min_steps, int(np.ceil(dist / speed)), int(np.ceil(ang / 0.06)))
        for i in range(1, n + 1):
            a = i / n
            s = a * a * (3 - 2 * a)   # smoothstep: zero speed at both ends
            yield start + s * (goal - start), slerp(q0, quat, s), c0 + s * (c1 - c0)

    def _wait(self, arm: str, steps: int) -> Iterator[Target]:
        for _ in range(steps):
            yield self.layer.pos[arm].copy(), self.layer.quat[arm].copy(), self.trigger[arm]

    def _home(self, arm: str) -> Iterator[Target]:
        p, R = self.layer.ik[arm].forward(HOME_ARM[arm])
        yield from self._line(arm, p, mat_to_quat(R), 0.0)

    # --- skills (one per PA) -------------------------------------------------------------------------------
    def skill(self, step: PAStep) -> Iterator[Target]:
        fn = getattr(self, f"_skill_{step.pa}", None)
        if fn is None:
            raise ValueError(f"unknown primitive action {step.pa!r}")
        yield from fn(step)

    def _grasp_plan(self, arm: str, body: str) -> GraspPlan:
        env = self.env
        bid = env.h.body_id[body]
        base = env.data.xpos[env.h.body_id[f"{arm}_base"]]
        yaw = yaw_of(env.data.xquat[bid])
        if body in HANDLES:
            # taken by its handle: a bar along the body's y axis, planned like a thin box
            handle = HANDLES[body]
            site = env.data.site_xpos[env.h.site_id[f"{body}_handle"]].copy()
            bar = ObjectSpec(f"{body}_handle", "fixture", "box", handle.half, 0.02, (0, 0, 0, 1))
            surface = env.h.table_z if handle.below is None else site[2] - handle.below
            return plan_grasp(bar, site, yaw, base, arm, surface, handle.thumb_back)
        return plan_grasp(self._spec(body), env.data.xpos[bid].copy(), yaw, base, arm, env.h.table_z)

    def grasp_preset(self, arm: str, body: str) -> GraspPlan:
        """Plans the grasp of `body` and sets the hand's closure synergy for it (the device's per-object preset)."""
        plan = self._grasp_plan(arm, body)
        self.layer.set_synergy(arm, PRE_SYNERGY, np.stack([HAND_OPEN, plan.hand_pre, plan.hand_fingers,
                                                           plan.hand_closed]))
        return plan

    def pa_preset(self, step: PAStep) -> GraspPlan | None:
        """The hand preset the device selects when an arm starts `step` (returns the grasp plan for a grasp):
        a grasp gets the object's grasp synergy, a pull the hook, a push of the drawer or the tray the plain fist;
        every other PA keeps the hand's current preset (a held object stays held the same way)."""
        if step.pa == "grasp":
            return self.grasp_preset(step.arm, step.body)
        if step.pa == "pull":
            self.hook_preset(step.arm)
        elif step.pa == "push" and step.body not in self.slot_objects and step.body != "cup":
            self.layer.reset_synergy(step.arm)
        return None

    def hook_preset(self, arm: str) -> None:
        """The pull preset: the fingers curl part-way into a hook, the thumb tucked under the palm."""
        hook = np.stack([HAND_OPEN, HAND_OPEN + PULL_HOOK_CLOSURE * (HAND_CLOSED - HAND_OPEN)])
        hook[:, 12:] = thumb_joints_for(-0.035, -0.03, arm)   # thumb tucked under the palm, out of the way
        self.layer.set_synergy(arm, np.array([0.0, 1.0]), hook)

    def _skill_grasp(self, step: PAStep) -> Iterator[Target]:
        arm = step.arm
        plan = self.grasp_preset(arm, step.body)
        above = plan.site_pos + np.array([0, 0, 0.08])
        yield from self._line(arm, above, plan.quat, (0.0, 1 / 3))
        yield from self._line(arm, plan.site_pos, plan.quat, 1 / 3, speed=0.006)
        yield from self._line(arm, plan.site_pos, plan.quat, (1 / 3, 2 / 3), min_steps=12)
        yield from self._line(arm, plan.site_pos, plan.quat, (2 / 3, 1.0), min_steps=10)
        self.trigger[arm] = 1.0
        yield from self._wait(arm, 8)   # let the squeeze build before the object has to carry its weight
        yield from self._line(arm, plan.site_pos + np.array([0, 0, 0.05]), plan.quat, 1.0, speed=0.003)
        yield from self._wait(arm, 3)

    def _skill_lift(self, step: PAStep) -> Iterator[Target]:
        arm = step.arm
        rest = self.env.pred.rest_z[step.body]
        rise = 0.12 - (self._pos(step.body)[2] - rest)
        goal = self.layer.pos[arm] + np.array([0, 0, max(rise, 0.0)])
        yield from self._line(arm, goal, self.layer.quat[arm], 1.0, speed=0.006)
        yield from self._wait(arm, 4)

    def _carry_goal(self, arm: str, body: str, xy: np.ndarray, bottom_z: float,
                    quat: np.ndarray | None = None) -> np.ndarray:
        """Site position that puts `body`'s centre over xy with its bottom at bottom_z, given how it sits in
        the hand now (and with the hand turned to `quat`, if given)."""
        R_now = quat_to_mat(self.layer.quat[arm])
        offset_palm = R_now.T @ (self._pos(body) - self._site(arm))   # object in the hand, palm frame
        R = quat_to_mat(quat) if quat is not None else R_now
        offset = R @ offset_palm
        half_h = self._pos(body)[2] - self._bottom(body)
        return np.array([xy[0] - offset[0], xy[1] - offset[1], bottom_z + half_h - offset[2]])

    def _drop_point(self, arm: str, target: str) -> tuple[np.ndarray, np.ndarray]:
        """Where in a shared container this arm puts its object (each arm uses its own half, nearer its
        base, so both stay in reach and the objects do not land on each other), and the hand orientation
        for it (fingers pointing away from the shoulder)."""
        r = self.env.pred.region(target)
        side = 1.0 if arm == "left" else -1.0
        xy = r.centre[:2].copy()
        if target in DROP_OFFSETS:
            xy += np.array([DROP_OFFSETS[target][0], side * DROP_OFFSETS[target][1]])
        base = self.env.data.xpos[self.env.h.body_id[f"{arm}_base"]]
        return xy, palm_down_quat(float(np.arctan2(xy[1] - base[1], xy[0] - base[0])))

    def _bottom(self, body: str) -> float:
        if body in self.slot_objects:
            return self._pos(body)[2] - self._spec(body).half_height
        return self._pos(body)[2] - (self.env.pred.rest_z[body] - self.env.h.table_z)

    def _skill_move(self, step: PAStep) -> Iterator[Target]:
        arm, body = step.arm, step.body
        r = self.env.pred.region(step.target)
        if step.target == "pour_spot":
            bottom = self.env.h.table_z + POUR_HEIGHT
            xy, quat = r.centre[:2].copy(), self.layer.quat[arm].copy()
        else:
            bottom = max(r.entry_height + CARRY_CLEARANCE, self._bottom(body))
            xy, quat = self._drop_point(arm, step.target)
        goal = self._carry_goal(arm, body, xy, bottom, quat)
        if goal[2] > self.layer.pos[arm][2]:   # rise first, then travel level: nothing is swept through a rim
            up = self.layer.pos[arm].copy()
            up[2] = goal[2]
            yield from self._line(arm, up, self.layer.quat[arm], 1.0, speed=0.006)
        yield from self._line(arm, goal, quat, 1.0, speed=CARRY_SPEED)
        yield from self._settle_over(arm, body, xy, bottom, quat)

    def _settle_over(self, arm: str, body: str, xy: np.ndarray, bottom: float, quat: np.ndarray,
                     tol: float = 0.008, passes: int = 5) -> Iterator[Target]:
        """Closed loop: the object shifts in the hand while it is carried, so re-aim from where it really is
        until it hangs within `tol` of xy."""
        for _ in range(passes):
            yield from self._wait(arm, 3)
            if float(np.hypot(*(self._pos(body)[:2] - xy))) < tol:
                return
            yield from self._line(arm, self._carry_goal(arm, body, xy, bottom, quat), quat, 1.0, speed=0.004)

    def _skill_release(self, step: PAStep) -> Iterator[Target]:
        arm, body = step.arm, step.body
        r = self.env.pred.region(step.target)
        xy, _ = self._drop_point(arm, step.target)
        goal = self._carry_goal(arm, body, xy, r.floor + RELEASE_DROP)
        yield from self._line(arm, goal, self.layer.quat[arm], 1.0, speed=0.005)
        yield from self._let_go(arm, gentle=step.target in MOVABLE_CONTAINERS)
        yield from self._home(arm)
        yield from self._watch_rest(arm, body)

    def _let_go(self, arm: str, gentle: bool) -> Iterator[Target]:
        """Opens the hand where it is and rises 10 cm.

        Gentle: straightening the fingers would shove what they wrap (e.g. a drawer that slides), so the thumb
        goes back first, the curled fingers slide off the object's far side, the hand rises, and only
        then does it open."""
        goal, quat = self.layer.pos[arm].copy(), self.layer.quat[arm].copy()
        if gentle:
            yield from self._line(arm, goal, quat, (1.0, 2 / 3), min_steps=8)
            self.trigger[arm] = 2 / 3
            back = goal - 0.025 * quat_to_mat(quat)[:, 2] + np.array([0, 0, 0.005])
            yield from self._line(arm, back, quat, 2 / 3, min_steps=6)
            yield from self._line(arm, back + np.array([0, 0, 0.1]), quat, 2 / 3)
            self.trigger[arm] = 0.0
            yield from self._line(arm, self.layer.pos[arm], quat, (2 / 3, 0.0), min_steps=6)
        else:
            yield from self._line(arm, goal, quat, (1.0, 1 / 3), min_steps=8)
            self.trigger[arm] = 0.0
            yield from self._line(arm, goal, quat, (1 / 3, 0.0), min_steps=4)
            yield from self._line(arm, goal + np.array([0, 0, 0.1]), quat, 0.0)

    def _watch_rest(self, arm: str, body: str) -> Iterator[Target]:
        """Waits (up to 35 steps) for a let-go object to come to rest: a fruit may roll in a tray a while."""
        yield from self._wait(arm, 5)
        for _ in range(30):
            if self.env.pred.speed(body) < 0.5 * REST_SPEED:
                break
            yield from self._wait(arm, 1)

    def _skill_hold(self, step: PAStep) -> Iterator[Target]:
        arm = step.arm
        yaw = self.pour_yaw.pop(arm, None)
        if yaw is not None:   # after a pour: back upright, still holding
            yield from self._line(arm, self.layer.pos[arm], palm_down_quat(yaw), 1.0, min_steps=15)
        yield from self._wait(arm, 15)

    def _skill_tilt(self, step: PAStep) -> Iterator[Target]:
        arm = step.arm
        env = self.env
        tip_id, mouth_id = env.h.site_id["kettle_spout_tip"], env.h.site_id["cup_mouth"]
        R = quat_to_mat(self.layer.quat[arm])
        yaw = float(np.arctan2(R[1, 2], R[0, 2]))   # the hand axis (palm z) heading
        self.pour_yaw[arm] = yaw
        # roll about the hand axis; the sign that turns the spout (+y of the kettle) downward
        sign = -1.0 if arm == "right" else 1.0
        kettle = env.h.body_id["kettle"]
        extra, streak = 0.0, 0
        for i in range(1, 121):
            tilt = tilt_of(env.data.xquat[kettle])
            if i > 30 and tilt < POUR_ROLL - 0.1:
                # the kettle turns back in the grip under its own weight: roll the hand further to make up
                extra = min(extra + 0.02, POUR_ROLL_MAX - POUR_ROLL)
            roll = sign * (POUR_ROLL * min(1.0, i / 30) + extra)
            streak = streak + 1 if env.pred.pouring() else 0
            if streak >= 4:
                break   # pouring steadily: done
            tip, mouth = env.data.site_xpos[tip_id], env.data.site_xpos[mouth_id]
            err = np.zeros(3)
            err[:2] = mouth[:2] - tip[:2]
            err[2] = (mouth[2] + POUR_TIP_ABOVE) - tip[2]
            pos = self.layer.pos[arm] + np.clip(0.5 * err, -0.008, 0.008)
            yield pos, palm_down_quat(yaw, roll), 1.0

    def _skill_push(self, step: PAStep) -> Iterator[Target]:
        arm, body = step.arm, step.body
        if body == "drawer":
            yield from self._push_drawer(arm)
        elif body == "cup":
            yield from self._push_held(arm, body, step.target)
        else:
            yield from self._push_tray(arm, body, step.target)


    def _push_drawer(self, arm: str) -> Iterator[Target]:
        env = self.env
        self.layer.reset_synergy(arm)
        handle = env.data.site_xpos[env.h.site_id["drawer_handle"]].copy()
        quat = palm_down_quat(0.0)
        # knuckles of the fist face +x; start behind the handle at its height
        # behind the handle, a little toward the left half of the front: keeps the start in the arm's reach
        start = handle + np.array([-0.10, 0.04, 0.03])
        yield from self._line(arm, start + np.array([0, 0, 0.06]), quat, (0.0, 1.0))
        yield from self._line(arm, start, quat, 1.0, speed=0.006)
        for _ in range(60):
            if env.pred.drawer_opening() <= 0.002:
                break
            yield self.layer.pos[arm] + np.array([0.006, 0, 0]), quat, 1.0
        yield from self._line(arm, self.layer.pos[arm] + np.array([-0.08, 0, 0.06]), quat, 1.0)

    def _push_tray(self, arm: str, body: str, target: str) -> Iterator[Target]:
        env = self.env
        self.layer.reset_synergy(arm)
        zone = env.pred.region(target).centre
        tray = self._pos(body)
        direction = np.append((zone - tray)[:2], 0.0)
        direction /= max(np.linalg.norm(direction), 1e-9)
        quat = palm_down_quat(float(np.arctan2(direction[1], direction[0])))
        contact = tray - direction * 0.16 + np.array([0, 0, 0.035])
        yield from self._line(arm, contact + np.array([0, 0, 0.08]), quat, (0.0, 1.0))
        yield from self._line(arm, contact, quat, 1.0, speed=0.006)
        for _ in range(80):
            tray = self._pos(body)
            if np.hypot(*(zone[:2] - tray[:2])) < 0.02:
                break
            yield self.layer.pos[arm] + 0.005 * direction, quat, 1.0
        yield from self._line(arm, self.layer.pos[arm] + np.array([0, 0, 0.08]) - 0.04 * direction, quat, 1.0)

    def _push_held(self, arm: str, body: str, target: str) -> Iterator[Target]:
        """Sets the held object down and slides it along the table into the zone, then lets go."""
        zone = self.env.pred.region(target).centre
        down = self._carry_goal(arm, body, self._pos(body)[:2], self.env.h.table_z + 0.004)
        yield from self._line(arm, down, self.layer.quat[arm], 1.0, speed=0.005)
        for _ in range(4):
            # closed loop: a cup dragged along the table lags in the grip, so re-aim from where it really is
            goal = self._carry_goal(arm, body, zone[:2], self.env.h.table_z + 0.002)
            yield from self._line(arm, goal, self.layer.quat[arm], 1.0, speed=0.006)
            yield from self._wait(arm, 3)
            if float(np.hypot(*(self._pos(body)[:2] - zone[:2]))) < PUSH_TOL:
                break
        # the fingers hook around the handle: a gentle let-go would drag the object along, so open in place
        yield from self._let_go(arm, gentle=False)
        yield from self._home(arm)
        yield from self._watch_rest(arm, body)

    def _skill_pull(self, step: PAStep) -> Iterator[Target]:
        env = self.env
        arm = step.arm
        self.hook_preset(arm)
        handle = env.data.site_xpos[env.h.site_id["drawer_handle"]].copy()
        quat = palm_down_quat(0.0)
        # the fingers reach over the bar and curl down behind it, then the hand draws back
        above = handle + np.array([PULL_HOOK[0], 0.0, PULL_HOOK[1]])
        yield from self._line(arm, above + np.array([0, 0, 0.06]), quat, 0.0)
        yield from self._line(arm, above, quat, 0.0, speed=0.006)
        yield from self._line(arm, above, quat, (0.0, 1.0), min_steps=12)
        for _ in range(80):
            if env.pred.drawer_opening() >= 0.13:
                break
            yield self.layer.pos[arm] + np.array([-0.004, 0, 0]), quat, 1.0
        yield from self._line(arm, self.layer.pos[arm], quat, (1.0, 0.0), min_steps=6)
        yield from self._line(arm, self.layer.pos[arm] + np.array([0, 0, 0.08]), quat, 0.0)

    # --- running ---------------------------------------------------------------------------------------------
    def run_steps(self, steps: tuple[PAStep, ...], record: bool = True, max_steps: int = 2500) -> Episode:
        """Runs plan steps with both arms concurrently; returns the recorded episode."""
        env = self.env
        self._last_obs = env._obs()
        self.episode = Episode(env.config.task, steps=tuple(steps)) if record else None
        ep = self.episode or Episode(env.config.task, steps=tuple(steps))
        queues = {arm: [s for s in steps if s.arm == arm] for arm in ARMS}
        done: set[str] = set()
        current: dict[str, tuple[PAStep, Iterator[Target], int] | None] = {arm: None for arm in ARMS}
        idle = {arm: self._wait_forever(arm) for arm in ARMS}
        known = {s.key for s in steps}

        def start_next(arm: str) -> None:
            if current[arm] is None and queues[arm]:
                nxt = queues[arm][0]
                if all(a in done or a not in known for a in nxt.after):
                    queues[arm].pop(0)
                    current[arm] = (nxt, self.skill(nxt), len(ep.frames))

        for _ in range(max_steps):
            targets = {}
            for arm in ARMS:
                start_next(arm)
                tgt = None
                while current[arm] is not None and tgt is None:
                    s, gen, first = current[arm]
                    tgt = next(gen, None)
                    if tgt is None:   # skill finished: judge it now (the env refreshed its predicates)
                        ep.pa_results[s.key] = env.pred.check(s.pa, s.arm, s.body, s.target)
                        ep.pa_spans[s.key] = (first, max(first, len(ep.frames) - 1))
                        done.add(s.key)
                        current[arm] = None
                        start_next(arm)
                targets[arm] = tgt if tgt is not None else next(idle[arm])
            if all(current[a] is None and not queues[a] for a in ARMS):
                break
            self._step(targets)
            if self.episode is not None:
                # the sparse reward of each running PA: its predicate on the state this step produced
                self.episode.frames[-1]["checks"] = {
                    s.key: env.pred.check(s.pa, s.arm, s.body, s.target)
                    for s, _, _ in (current[a] for a in ARMS if current[a] is not None)}
        for s in steps:
            ep.pa_results.setdefault(s.key, False)
        self.episode = None
        return ep

    def _wait_forever(self, arm: str) -> Iterator[Target]:
        while True:
            yield self.layer.pos[arm].copy(), self.layer.quat[arm].copy(), self.trigger[arm]

    def run_task(self, record: bool = True) -> Episode:
        """Performs the env's whole LH task (its reference plan)."""
        return self.run_steps(reference_plan(self.env.config.task), record)


def run_pa(env: BimanualEnv, pa: str, arm: str, body: str | None = None, target: str | None = None,
           record: bool = True) -> Episode:
    """Performs one PA (with the steps it needs first, e.g. grasp before lift) on a reset env."""
    check_arm(arm)
    plan = reference_plan(env.config.task)
    mine = [s for s in plan if s.arm == arm and (body is None or s.body == body)]
    if pa == "pull":
        if env.h.drawer_qpos < 0:
            raise ValueError(f"PA 'pull' needs the drawer of task 'lh2'; task {env.config.task!r} has none")
        return ScriptedOperator(env).run_steps((PAStep(arm, "pull", "drawer"),), record)
    idx = next((i for i, s in enumerate(mine) if s.pa == pa), None)
    if idx is None:
        valid = sorted({s.pa for s in plan if s.arm == arm} | ({"pull"} if env.h.drawer_qpos >= 0 else set()))
        raise ValueError(f"PA {pa!r} is not part of task {env.config.task!r} for the {arm} arm; valid: {valid}")
    steps = tuple(PAStep(s.arm, s.pa, s.body, s.target) for s in mine[: idx + 1])
    return ScriptedOperator(env).run_steps(steps, record)
