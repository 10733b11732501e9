"""The one compiler from the reward spec (data) to the reward function R_LLM(o_t) of eq. (2). Nothing generated
is executed: the spec only fills in numbers of these fixed terms.

    R_LLM = sum_i [ active_i * (R_dist_i + R_align_i) + done_i * w_success_i ] - P_pen

- step i is *done* once its PA predicate latched in plan order (the env's ``pa_done``), *active* while it is
  next for its arm and the steps it waits for are done;
- R_dist_i = w_dist * (1 - tanh(|p_hand - p_g| / dist_scale)), p_hand the step arm's grasp site, p_g its goal
  (a world point, or a point moving with a body);
- R_align_i = w_align * (1 - |tilt(R_obj) - tilt_g| / pi), tilt = angle of the object's z axis from vertical;
- P_pen = collision * (robot contacts with the table, or of arm links with anything) + joint_limit * (joints
  within 5% of a range end; arm joints: the open hand rests against its finger stops by design).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from maptca.planner.schema import PlannerReply, RewardTerm
from maptca.sim.geometry import tilt_of
from maptca.sim.plans import PAStep
from maptca.sim.robot import ARM_JOINTS

LIMIT_MARGIN = 0.05   # fraction of a joint's range counted as "at the limit"


def to_pa_steps(reply: PlannerReply) -> tuple[PAStep, ...]:
    """The reply's steps as env plan steps (keys ``arm/pa/object``; waits renamed to those keys)."""
    key_of = {s.id: f"{s.arm}/{s.pa}/{s.object}" for s in reply.steps}
    return tuple(PAStep(s.arm, s.pa, s.object, s.target, tuple(key_of[a] for a in s.after if a in key_of))
                 for s in reply.steps)


@dataclass
class _Term:
    key: str            # the env plan key of its step
    arm: str
    spec: RewardTerm
    body_id: int        # the goal's body (frame="body"), else -1
    obj_id: int         # the manipulated object (for R_align)
    waits: tuple[str, ...]


class RewardLLM:
    """R_LLM for one scene; call it with the env after each step: ``reward, terms = r(env)``."""

    def __init__(self, reply: PlannerReply, model: mujoco.MjModel):
        steps = to_pa_steps(reply)
        prev: dict[str, str] = {}
        self.terms: list[_Term] = []
        specs = {t.step: t for t in reply.rewards}

        def body(name: str | None) -> int:
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) if name else -1
            if name and i < 0:
                raise ValueError(f"reward spec names body {name!r}, which is not in the scene")
            return i

        for s, k in zip(reply.steps, steps):
            spec = specs.get(s.id)
            waits = k.after + ((prev[s.arm],) if s.arm in prev else ())
            prev[s.arm] = k.key
            if spec is None:
                raise ValueError(f"reward spec has no term for step {s.id!r}")
            self.terms.append(_Term(k.key, s.arm, spec, body(spec.goal.body if spec.goal.frame == "body" else None),
                                    body(s.object), waits))
        self.penalties = reply.penalties
        self.site = {arm: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{arm}_grasp") for arm in ("left", "right")}
        bodies = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(b)) or "" for b in model.geom_bodyid]
        self.table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table_top")
        hand_parts = ("palm", "ff", "mf", "rf", "th", "hand")
        self.robot_geoms = {g for g, b in enumerate(bodies) if b.startswith(("left_", "right_"))}
        self.arm_geoms = {g for g in self.robot_geoms if not any(p in bodies[g] for p in hand_parts)}
        # arm joints only: the open hand rests against its finger stops by design
        jnt = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{arm}_{j}") for arm in ("left", "right")
               for j in ARM_JOINTS]
        self.jnt_qadr = model.jnt_qposadr[jnt]
        lo, hi = model.jnt_range[jnt, 0], model.jnt_range[jnt, 1]
        self.jnt_lo, self.jnt_hi = lo + LIMIT_MARGIN * (hi - lo), hi - LIMIT_MARGIN * (hi - lo)

    def goal(self, term: _Term, data: mujoco.MjData) -> np.ndarray:
        p = np.asarray(term.spec.goal.position, dtype=float)
        return data.xpos[term.body_id] + p if term.body_id >= 0 else p

    def __call__(self, env) -> tuple[float, dict[str, float]]:
        return self.evaluate(env.data, env.pa_done)

    def evaluate(self, data: mujoco.MjData, done: dict[str, bool]) -> tuple[float, dict[str, float]]:
        """Eq. (2) on the physical state `data`, given which plan steps are done."""
        terms: dict[str, float] = {}
        r_dist = r_align = r_success = 0.0
        for t in self.terms:
            if done.get(t.key, False):
                r_success += t.spec.w_success
                continue
            if not all(done.get(w, False) for w in t.waits):
                continue
            rd, ra = self._shaped(t, data)
            terms[f"dist/{t.key}"] = rd
            r_dist += rd
            if ra is not None:
                terms[f"align/{t.key}"] = ra
                r_align += ra
        collisions = self._collisions(data)
        at_limit = int(np.count_nonzero((data.qpos[self.jnt_qadr] < self.jnt_lo) | (data.qpos[self.jnt_qadr] > self.jnt_hi)))
        p_pen = self.penalties.collision * collisions + self.penalties.joint_limit * at_limit
        terms.update({"r_dist": r_dist, "r_align": r_align, "r_success": r_success, "p_pen": p_pen,
                      "collisions": float(collisions), "joints_at_limit": float(at_limit)})
        return r_dist + r_align + r_success - p_pen, terms

    def progress(self, data: mujoco.MjData, done: dict[str, bool]) -> np.ndarray:
        """R_LLM(o_t) per plan step, the policy's view of the plan's state: (S, 3) rows of
        [done, active (next for its arm, waits met), its shaped term R_dist + R_align (0 unless active)]."""
        out = np.zeros((len(self.terms), 3))
        for i, t in enumerate(self.terms):
            if done.get(t.key, False):
                out[i, 0] = 1.0
                continue
            if not all(done.get(w, False) for w in t.waits):
                continue
            rd, ra = self._shaped(t, data)
            out[i, 1:] = 1.0, rd + (ra or 0.0)
        return out

    def _shaped(self, t: _Term, data: mujoco.MjData) -> tuple[float, float | None]:
        """An active step's R_dist and its R_align (None when the step has no tilt goal)."""
        v = data.site_xpos[self.site[t.arm]] - self.goal(t, data)
        d = math.sqrt(v.dot(v))   # np.linalg.norm's formula without its call overhead (every step, every active PA)
        rd = t.spec.w_dist * (1.0 - np.tanh(d / t.spec.dist_scale))
        if t.spec.goal_tilt_deg is None or t.spec.w_align <= 0:
            return rd, None
        err = abs(tilt_of(data.xquat[t.obj_id]) - np.deg2rad(t.spec.goal_tilt_deg))
        return rd, t.spec.w_align * (1.0 - err / np.pi)

    def _collisions(self, data: mujoco.MjData) -> int:
        n = 0
        for i in range(data.ncon):
            g1, g2 = int(data.contact.geom1[i]), int(data.contact.geom2[i])
            robot1, robot2 = g1 in self.robot_geoms, g2 in self.robot_geoms
            if robot1 == robot2:
                continue   # robot-robot (the hands touching each other) or no robot at all
            g, other = (g1, g2) if robot1 else (g2, g1)
            if other == self.table or g in self.arm_geoms:
                n += 1
        return n
