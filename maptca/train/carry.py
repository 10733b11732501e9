"""The label of a push of an object the hand carries (lh3: the cup, set down and slid along the table to the
person), as a function of where the object and the hand are: `CarryStroke`.

Why: the scripted operator sets the cup down and slides it along lines of 5-6 mm a frame (it lags in the grip
when dragged faster: `ScriptedOperator._push_held`), so each demo frame's target is a few millimetres ahead of the
hand, and the policy sees where its hand is through the cup it holds. The clone learns "target = here": on lh3's
100 test episodes the kept policy pushed the cup in 1 (of the 73 that reached the push), its target within a
millimetre of its hand, the cup held in the air (docs/experiments.md, "lh3's cup push"). From the same states, an
expert that aims 3 cm ahead of the hand (down until the cup is on the table, then toward where the demos left it)
pushed it in 17 of 17. These labels, in the demos (`relabel_pushes`) and as DAgger's (`KeyposeOracle`), are that
expert's. A policy that sees the hand in its VA frame, and not what the push does not depend on, learns them (the
push expert, `maptca.train.push_expert`); the stage's candidates, trained on them too, still held the cup in the
air (0.04 of 100 test episodes), so they are the push expert's labels only (`load_demos`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from maptca.policy.action import PER_ARM
from maptca.policy.features import arm_rows, carried_push_rows
from maptca.sim.robot import ARMS
from maptca.train.demos import DemoEpisode, step_frames

CARRY_LEAD = 0.03     # m: the target at most this far from the hand
SET_DOWN_RISE = 0.008   # m: the object higher than this above where it rested on the table is still set down
SET_DOWN_GAP = 0.003    # m: setting down aims the object this much above its resting height (no slam)
SLIDE_PRESS = 0.001     # m: sliding aims it this much above (kept on the table, not lifted off)
# the object is carried while the hand is within this of where the demos' hand held it (`CarryStroke.grip`); a
# dropped object is not (a DAgger scene's BC policy lost the cup in about half of the push frames it reached at
# seed 0, and the label then drove the empty hand toward the zone)
CARRY_GRIP_TOL = 0.03   # m


@dataclass(frozen=True)
class CarryStroke:
    """Sets the carried object down where it is, then slides it to where the demos left it. Positions in the
    world: the scene's table and the reward's zone are fixed in it."""

    body: int                 # VA index of the carried object
    rest_z: float             # m: its height resting on the table (the demos' first frames)
    destination: np.ndarray   # (2,) m: where the demos left it in the plane (their last frames)
    rotation: np.ndarray      # (6,) the demos' mean hand rotation over the step
    grip: np.ndarray          # (3,) m: the demos' mean hand position relative to the object over the step
    closure: float = 1.0      # it stays in the hand: the let-go comes after the step

    def label(self, va: np.ndarray, hand: np.ndarray) -> np.ndarray:
        """The hand's target (3,) for the VA frame `va` and the hand's position `hand` (3,)."""
        body = va[7 * self.body:7 * self.body + 3]
        rise = float(body[2]) - self.rest_z
        if rise > SET_DOWN_RISE:
            step = np.array([0.0, 0.0, SET_DOWN_GAP - rise])
        else:
            step = np.array([*(self.destination - body[:2]), SLIDE_PRESS - rise])
        dist = float(np.linalg.norm(step))
        return hand + (step if dist <= CARRY_LEAD else step * (CARRY_LEAD / dist))

    def carried(self, va: np.ndarray, hand: np.ndarray) -> bool:
        """Whether the hand at `hand` (3,) holds the object as the demos' did (`CARRY_GRIP_TOL`)."""
        body = va[7 * self.body:7 * self.body + 3]
        return float(np.linalg.norm(hand - body - self.grip)) <= CARRY_GRIP_TOL

    def action(self, va: np.ndarray, hand: np.ndarray) -> np.ndarray | None:
        """The arm's whole label (PER_ARM,): `label`'s target, the demos' rotation, the hand closed; None where
        the object is not `carried` (there is nothing to push)."""
        if not self.carried(va, hand):
            return None
        return np.concatenate([self.label(va, hand), self.rotation, [self.closure]])

    @classmethod
    def fit(cls, body: int, first: Sequence[np.ndarray], last: Sequence[np.ndarray], actions: Sequence[np.ndarray],
            grips: Sequence[np.ndarray]) -> "CarryStroke":
        """From each demo's first and last VA frames, the arm's actions (n, PER_ARM) over the step and its hand's
        positions relative to the object there (n, 3)."""
        rest = np.array([f[7 * body + 2] for f in first])
        where = np.array([f[7 * body:7 * body + 2] for f in last])
        rotation = np.concatenate(actions)[:, 3:PER_ARM - 1].mean(0)
        return cls(body, float(rest.mean()), where.mean(0), rotation, np.concatenate(grips).mean(0))


def fit_carry_strokes(episodes: Sequence[DemoEpisode], steps: Sequence, bodies: Sequence[str]
                      ) -> dict[int, CarryStroke]:
    """Per push of a carried object (a push that is not `free_push`) whose body the VA observes, its
    `CarryStroke`, fitted on the demos that run it (none where no demo does)."""
    rows = arm_rows([s.arm for s in steps])
    index = {b: i for i, b in enumerate(bodies)}
    out = {}
    for i in carried_push_rows(steps):
        s = steps[i]
        if s.body not in index:
            continue
        k = ARMS.index(s.arm)
        runs = [(e, step_frames(e, rows[s.arm], i)) for e in episodes]
        runs = [(e, t) for e, t in runs if len(t)]
        if not runs:   # no demo frame to relabel (what an oracle on it would need is checked where it is fitted)
            continue
        b = index[s.body]
        xyz = slice(7 * b, 7 * b + 3)
        # its last frame that shows the object (a hidden pose is NaN, `VAFeatures`)
        last = [e.va[np.flatnonzero(np.isfinite(e.va[:, xyz]).all(axis=1))[-1]] for e, _ in runs]
        out[i] = CarryStroke.fit(b, [e.va[0] for e, _ in runs], last,
                                 [e.action[t, k * PER_ARM:(k + 1) * PER_ARM] for e, t in runs],
                                 [e.hands[t, k] - e.va[t, xyz] for e, t in runs])
    return out
