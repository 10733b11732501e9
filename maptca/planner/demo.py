"""LH_demo: whole-task demonstrations synthesised from the DPA for a validated plan.

For each planned PA a demonstration of the same PA and arm is retrieved from the DPA (preferring the same
target, then the session the arm's previous demo came from, then the same object, then the same kind),
*retargeted* to this scene, and executed in simulation:

- the demo's hand pose at its first frame is expressed relative to its reference (the PA's object for grasp,
  lift, hold, pull, push; its target for move, release and tilt) and re-anchored on the same reference here
  (turned by the reference's yaw change where the shape has a heading), and the hand goes there first;
- then the demo's own task-space command deltas of that arm are replayed (turned the same way), closure
  included, with the hand preset the device uses for that PA and object (grasp synergy, pull hook).

Both arms run their steps concurrently with the plan's waits (the scripted operator's scheduler). Every frame
stores (s_t, a_t), R_LLM and its R_dist terms, and which plan step each arm is performing. A demo is kept
only if every executed PA met its success predicate (R_LLM's success conditions).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import mujoco
import numpy as np

from maptca.data.dpa import load_dpa, read_columns, read_dpa_meta
from maptca.data.features import ACTION_TASK_SPACE, OBS_ENV_STATE, OBS_STATE
from maptca.planner.reward import RewardLLM, to_pa_steps
from maptca.planner.schema import PlannerReply
from maptca.sim.env import BimanualEnv, EnvConfig
from maptca.sim.geometry import mat_to_quat, quat_to_mat, yaw_of
from maptca.sim.ik import ArmIK
from maptca.sim.objects import CATALOGUE
from maptca.sim.predicates import DRAWER_CLOSED
from maptca.sim.plans import PAStep
from maptca.sim.robot import ARMS, arm_slice
from maptca.sim.scene import compile_scene
from maptca.sim.task_space import CMD_PER_ARM
from maptca.teleop.scripted import CARRY_SPEED, SPEED, ScriptedOperator

log = logging.getLogger(__name__)

TARGET_REFERENCED = ("move", "release", "tilt")   # the spout must end over the cup, wherever the kettle is
TRACKED = ("move", "tilt")   # PAs whose outcome is where a held object's point ends up relative to the target
TRACK_GAIN, TRACK_MAX = 0.5, 0.006
CLOSING = 0.5    # trigger value at which a grasp's fingers are closing on the object
END_TOL = 0.01   # m: how close a moved object must hang to where the demo's did
SET_DOWN_STEP, SET_DOWN_MAX = 0.003, 0.04   # m: a release lowers the held object this much per step, at most
PUSH_STEP, PUSH_EXTRA_MAX = 0.003, 0.08      # m: a drawer push that fell short goes on this much per step, at most
HEADED_SHAPES = ("box", "ellipsoid")   # shapes whose yaw matters to a grasp (spheres and cylinders: none)


@dataclass
class DPASource:
    """The DPA's episodes in memory: per-episode rows and the frame arrays."""

    rows: list[dict]
    state: np.ndarray        # (N, 88)
    env_state: np.ndarray    # (N, 14) object pose, target pose
    command: np.ndarray      # (N, 14)
    start: dict[int, int]    # episode index -> first frame
    _fk: dict = field(default_factory=dict, repr=False)

    @classmethod
    def load(cls, root: str | Path) -> "DPASource":
        _, rows = read_dpa_meta(root)
        data = read_columns(load_dpa(root), "episode_index", OBS_STATE, OBS_ENV_STATE, ACTION_TASK_SPACE)
        ep = data["episode_index"].reshape(-1)
        start = {int(e): int(np.flatnonzero(ep == e)[0]) for e in np.unique(ep)}
        return cls(rows, data[OBS_STATE], data[OBS_ENV_STATE], data[ACTION_TASK_SPACE], start)

    def frames(self, episode: int, length: int) -> slice:
        return slice(self.start[episode], self.start[episode] + length)

    def hand_pose(self, row: dict, arm: str, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """The arm's grasp-site pose (position, quaternion) at one frame, by FK on the demo's scene."""
        if row["task"] not in self._fk:
            model = compile_scene(row["task"])
            self._fk[row["task"]] = {a: ArmIK(model, a) for a in ARMS}
        p, R = self._fk[row["task"]][arm].forward(self.state[frame, arm_slice(arm)])
        return p, mat_to_quat(R)

    def choose(self, step: PAStep, obj: str, rng: np.random.Generator, after: dict | None = None) -> dict | None:
        """A demo of the step's PA and arm: the same target, then the recording session that gave the arm's
        previous demo (`after`: its steps then start where the last one ended), then the same object, then
        kind; at random among ties."""
        cands = [r for r in self.rows if r["pa"] == step.pa and r["arm"] == step.arm]
        if not cands:
            return None
        kind = CATALOGUE[obj].kind if obj in CATALOGUE else None

        def score(r):
            # a demo toward another target is a different motion: the target decides first, then the object
            chained = after is not None and (r["session"], r["seed"]) == (after["session"], after["seed"])
            # an object never demonstrated (unseen): the demo of the one closest in the two sizes a top grasp
            # meets, the span the fingers close across and the height they close at, whatever its shape is
            # called (the strawberry is grasped like the peach, not like the pear, twice as long)
            alike = 0.0
            if obj in CATALOGUE and r["object"] in CATALOGUE:
                a, b = CATALOGUE[obj], CATALOGUE[r["object"]]
                alike = -20 * (abs(a.grasp_width - b.grasp_width) + abs(a.half_height - b.half_height))
            elif obj in CATALOGUE:
                alike = -5.0   # a fixture's demo (the kettle's handle) only when no catalogue object has one
            return (10 * (r["target"] == step.target) + 3 * chained + 2 * (r["object"] == obj) + alike
                    + 0.5 * (kind is not None and r["object"] in CATALOGUE and CATALOGUE[r["object"]].kind == kind))
        best = max(score(r) for r in cands)
        pool = [r for r in cands if score(r) == best]
        return pool[int(rng.integers(len(pool)))]


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


class RetargetingOperator(ScriptedOperator):
    """Performs plan steps by replaying retargeted DPA demonstrations instead of the scripted skills."""

    def __init__(self, env: BimanualEnv, source: DPASource, rng: np.random.Generator):
        super().__init__(env)
        self.source, self.rng = source, rng
        self.used: dict[str, int] = {}   # step key -> DPA episode replayed
        self.last_row: dict[str, dict | None] = {}   # arm -> the DPA row its previous step replayed

    def _reference(self, step: PAStep, env_pose: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """(position, yaw) of the step's reference: in the live scene, or from a DPA row's env state."""
        use_target = step.pa in TARGET_REFERENCED and step.target is not None
        if env_pose is not None:
            pose = env_pose[7:14] if use_target else env_pose[:7]
            return pose[:3].copy(), yaw_of(pose[3:7])
        name = step.target if use_target else step.body
        if name in self.env.h.body_id:
            bid = self.env.h.body_id[name]
            return self.env.data.xpos[bid].copy(), yaw_of(self.env.data.xquat[bid])
        return self.env.pred.region(name).centre.copy(), 0.0

    def skill(self, step: PAStep) -> Iterator:
        obj = self.slot_objects.get(step.body, step.body)
        row = self.source.choose(step, obj, self.rng, after=self.last_row.get(step.arm))
        self.last_row[step.arm] = row
        if row is None:
            raise ValueError(f"the DPA has no demonstration of {step.pa!r} by the {step.arm} arm")
        self.used[step.key] = int(row["episode_index"])
        arm, k = step.arm, ARMS.index(step.arm)
        frames = self.source.frames(row["episode_index"], row["length"])
        first = frames.start
        demo_ref, demo_yaw = self._reference(step, self.source.env_state[first])
        new_ref, new_yaw = self._reference(step)
        shape = CATALOGUE[obj].shape if obj in CATALOGUE else None
        turn = _rz(new_yaw - demo_yaw if shape in HEADED_SHAPES and step.pa not in TARGET_REFERENCED else 0.0)
        hand_p, hand_q = self.source.hand_pose(row, arm, first)
        start_p = new_ref + turn @ (hand_p - demo_ref)
        start_q = mat_to_quat(turn @ quat_to_mat(hand_q))
        cmds = self.source.command[frames, k * CMD_PER_ARM:(k + 1) * CMD_PER_ARM]
        plan = self.pa_preset(step)
        if step.pa == "grasp":
            # a demo of another object: the device's grasp preset for *this* one says where the hand closes, so
            # the demo is shifted sideways to be over that point when its fingers start to close
            j = int(np.argmax(cmds[:, 6] >= CLOSING))
            closing_p, _ = self.source.hand_pose(row, arm, first + j)
            shift = plan.site_pos - (new_ref + turn @ (closing_p - demo_ref))
            if row["object"] != obj:   # a demo of this very object already closes in the right place
                start_p = start_p + np.array([shift[0], shift[1], 0.0])   # heights: the demo's own
        if step.pa == "release" and self.env.pred.held(arm, step.body):
            # the move before it already put the object where the demo's hung: let go from right here
            start_p, start_q = self.layer.pos[arm].copy(), self.layer.quat[arm].copy()
        holding = step.pa not in ("grasp", "pull") and not (step.pa == "push" and step.body in ("drawer", "tray"))
        yield from self._line(arm, start_p, start_q, float(cmds[0, 6]), speed=CARRY_SPEED if holding else SPEED)
        # the demo's path of what matters (a moved object's centre, a tilted kettle's spout tip), re-anchored on
        # the live target: while the object is in the hand, the hand is steered so that the point follows the
        # path (the grip is never quite the demo's, so a pure replay drifts off the target)
        demo_points = self._tracked_points(step, self.source.env_state[frames, :7])
        demo_refs = self.source.env_state[frames, 7:10]
        path = lambda i: self._reference(step)[0] + turn @ (demo_points[i] - demo_refs[i])   # noqa: E731
        opening = self._opening_frame(cmds) if step.pa == "release" else -1
        push_end, push_dir = self._push_stroke(step, self.source.env_state[frames, :3], turn)
        for i, c in enumerate(cmds):
            if i == push_end:
                yield from self._push_home(arm, push_dir)
            if i == opening:
                yield from self._set_down(arm, step, obj, row, first + i)
            pos = self.layer.pos[arm] + turn @ c[:3]
            if i < opening and self._hand_on_container(arm, step.target):
                pos[2] = max(pos[2], self.layer.pos[arm][2])   # pressing the hand on would squeeze the object out
            if step.pa in TRACKED and self.env.pred.held(arm, step.body):
                err = path(min(i + 1, len(cmds) - 1)) - self._live_point(step)
                pos = pos + np.clip(TRACK_GAIN * err, -TRACK_MAX, TRACK_MAX)
            rot = turn @ c[3:6]
            dq = np.zeros(4)
            mujoco.mju_axisAngle2Quat(dq, rot / max(np.linalg.norm(rot), 1e-12), float(np.linalg.norm(rot)))
            quat = np.zeros(4)
            mujoco.mju_mulQuat(quat, dq, self.layer.quat[arm])
            self.trigger[arm] = float(c[6])
            yield pos, quat, float(c[6])
        if step.pa in TRACKED:
            # closed loop on the demo's end state: re-aim until the point is where the demo's was
            for _ in range(4):
                err = path(len(cmds) - 1) - self._live_point(step)
                if float(np.hypot(*err[:2])) < END_TOL:
                    break
                yield from self._line(arm, self.layer.pos[arm] + err, self.layer.quat[arm], 1.0, speed=0.004)
        if step.pa == "release":
            yield from self._watch_rest(arm, step.body)   # judged once it has settled, as the device's release is

    def _set_down(self, arm: str, step: PAStep, obj: str, row: dict, demo_frame: int) -> Iterator:
        """Before the fingers open, lowers the held object to the height above the container at which the
        demo let go of its own (bottoms compared: a smaller object hangs lower in the same grip) and dropped
        from higher up, the opening fingers flick it out over the rim. Stops early when the object rests on
        something or the hand touches the container."""
        body, target = step.body, step.target
        if target not in self.env.h.body_geoms or obj not in CATALOGUE or row["object"] not in CATALOGUE:
            return   # a zone on the table (nothing to set down in), or sizes unknown
        demo_pose = self.source.env_state[demo_frame]
        demo_clearance = demo_pose[2] - self._reference(step, demo_pose)[0][2] - CATALOGUE[row["object"]].half_height
        pred, hand = self.env.pred, self.env.h.hand_geoms[arm]
        target_z = self._reference(step)[0][2]

        def settled() -> bool:
            clearance = self._pos(body)[2] - target_z - CATALOGUE[obj].half_height
            return (clearance <= demo_clearance or not pred.held(arm, body) or self._hand_on_container(arm, target)
                    or pred.touching_anything_but(self.env.h.body_geoms[body], hand))
        yield from self._creep(arm, np.array([0.0, 0.0, -SET_DOWN_STEP]), SET_DOWN_MAX, settled)

    @staticmethod
    def _push_stroke(step: PAStep, demo_pos: np.ndarray, turn: np.ndarray) -> tuple[int, np.ndarray | None]:
        """For a drawer push: the frame at which the demo's drawer came to its end (then the hand withdraws) and
        the horizontal direction it slid in; (-1, None) for every other step."""
        if step.pa != "push" or step.body != "drawer":
            return -1, None
        moved = demo_pos[:, :2] - demo_pos[0, :2]
        dist = np.linalg.norm(moved, axis=1)
        end = int(np.argmax(dist >= dist.max() - 1e-3))
        if dist[end] < 0.01:
            return -1, None
        d = turn[:2, :2] @ (moved[end] / dist[end])
        return end + 1, np.array([d[0], d[1], 0.0])

    def _push_home(self, arm: str, direction: np.ndarray) -> Iterator:
        """Closed loop on the push demo's end state (the drawer shut): the hand never quite follows the demo's
        stroke, and one that falls short leaves the drawer ajar."""
        yield from self._creep(arm, PUSH_STEP * direction, PUSH_EXTRA_MAX,
                               lambda: self.env.pred.drawer_opening() <= 0.5 * DRAWER_CLOSED)

    def _creep(self, arm: str, delta: np.ndarray, max_dist: float, done: Callable[[], bool]) -> Iterator:
        """Moves the hand by `delta` per step, grip and orientation held, until `done()` or `max_dist`."""
        for _ in range(int(max_dist / np.linalg.norm(delta))):
            if done():
                return
            yield self.layer.pos[arm] + delta, self.layer.quat[arm].copy(), self.trigger[arm]

    @staticmethod
    def _opening_frame(cmds: np.ndarray) -> int:
        """The first frame at which a release demo's fingers start to open; -1 if they never do."""
        opens = cmds[:, 6] < cmds[0, 6] - 1e-3
        return int(np.argmax(opens)) if opens.any() else -1

    def _hand_on_container(self, arm: str, target: str | None) -> bool:
        """Whether the thumb bears on the container (on a bowl's floor; not brushing a wall): pressed on, it
        pries the object out of the fingers. (The ring finger, which holds nothing, may rest on a wall.)"""
        container = self.env.h.body_geoms.get(target)
        return container is not None and self.env.pred.bearing_on(self.env.h.thumb_geoms[arm], container)

    def _tracked_points(self, step: PAStep, poses: np.ndarray) -> np.ndarray:
        """(T, 3): the tracked point of each object pose (T, 7): the spout tip for a tilt, else the centre."""
        if step.pa != "tilt":
            return poses[:, :3]
        tip = self.env.model.site_pos[self.env.h.site_id["kettle_spout_tip"]]
        return np.stack([p[:3] + quat_to_mat(p[3:7]) @ tip for p in poses])

    def _live_point(self, step: PAStep) -> np.ndarray:
        if step.pa == "tilt":
            return self.env.data.site_xpos[self.env.h.site_id["kettle_spout_tip"]].copy()
        return self._pos(step.body)


@dataclass
class LHDemo:
    """One synthesised whole-task demonstration (T frames)."""

    seed: int
    success: bool
    pa_results: dict[str, bool]
    source_episodes: dict[str, int]
    state: np.ndarray           # (T, 88)
    environment_state: np.ndarray   # (T, 7 * n_objects)
    action: np.ndarray          # (T, 44)
    command: np.ndarray         # (T, 14)
    reward: np.ndarray          # (T,) R_LLM
    r_dist: np.ndarray          # (T,) the R_dist part of R_LLM
    step_index: np.ndarray      # (T, 2) the plan step each arm performs (index into the plan; -1: none)
    progress: np.ndarray        # (T, S, 3) R_LLM(o_t) per plan step at s_t (RewardLLM.progress): what the policy sees
    reward_now: np.ndarray      # (T,) R_LLM(o_t) at s_t (before the step; `reward` is after it)
    target_pose: np.ndarray     # (T, 2, 7) per arm the task-space layer's target (position, quaternion) after the step


def synthesize(task: str, objects: tuple[str, ...], reply: PlannerReply, source: DPASource, seed: int) -> LHDemo:
    """One LH demo of `reply` on the scene of `task` randomised from `seed`, from retargeted DPA episodes."""
    return record_demo(task, objects, reply, seed, lambda env, rng: RetargetingOperator(env, source, rng))


def record_demo(task: str, objects: tuple[str, ...], reply: PlannerReply, seed: int,
                make_operator: Callable[[BimanualEnv, np.random.Generator], ScriptedOperator]) -> LHDemo:
    """One whole-task demonstration of `reply`'s plan by the operator `make_operator(env, rng)` builds (the
    retargeting operator for LH_demo, the teleop module's scripted operator for the LH teleop baseline), with
    the plan's state and reward as `reply`'s reward spec scores it."""
    steps = to_pa_steps(reply)
    env = BimanualEnv(EnvConfig(task=task, objects=objects, action_mode="task"), plan=steps)
    try:
        reward_fn = env.reward_fn = RewardLLM(reply, env.model)
        env.reset(seed=seed)
        op = make_operator(env, np.random.default_rng(seed))
        # the plan's state as the policy will see it online, taken at s_t before each step
        op.frame_extras = lambda: {"progress": reward_fn.progress(env.data, env.pa_done),
                                   "reward_now": reward_fn.evaluate(env.data, env.pa_done)[0],
                                   "layer_pose": _layer_pose(env.layer)}
        ep = op.run_steps(steps, max_steps=2500)
        final_pose = _layer_pose(env.layer)
    finally:
        env.close()
    index = {s.key: i for i, s in enumerate(steps)}
    labels = np.full((len(ep.frames), 2), -1, dtype=np.int64)
    for t, f in enumerate(ep.frames):
        for key in f.get("checks", {}):
            labels[t, ARMS.index(key.split("/")[0])] = index[key]
    return LHDemo(seed=seed, success=ep.success, pa_results=dict(ep.pa_results),
                  source_episodes=dict(getattr(op, "used", {})),
                  state=np.stack([f["state"] for f in ep.frames]),
                  environment_state=np.stack([f["environment_state"] for f in ep.frames]),
                  action=np.stack([f["action"] for f in ep.frames]), command=np.stack([f["command"] for f in ep.frames]),
                  reward=np.array([f["reward"] for f in ep.frames]),
                  r_dist=np.array([f["reward_terms"].get("r_dist", 0.0) for f in ep.frames]), step_index=labels,
                  progress=np.stack([f["progress"] for f in ep.frames]),
                  reward_now=np.array([f["reward_now"] for f in ep.frames]),
                  # the target after step t is the one before step t + 1
                  target_pose=np.stack([f["layer_pose"] for f in ep.frames[1:]] + [final_pose]))


def _layer_pose(layer) -> np.ndarray:
    return np.stack([np.concatenate([layer.pos[arm], layer.quat[arm]]) for arm in ARMS])
