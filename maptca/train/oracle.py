"""The keypose oracle, DAgger's expert (`maptca.train.dagger`): for a frame the cloned policy reached, the
action the demos would have taken there. A lift, move, tilt or release is labelled with the pose the demos rest at
for that step, taken relative to the body the step is about; a grasp or a push with the demos' mean trajectory of
the step at the same time into it.

Why: with a few demos that share one timeline, a cloned policy keys its decisions to the time and to where the
objects are, and fails at the same steps on every seed (the second move lowers near the bowl; the release waits
for the demos' time of day). The labels of those steps are almost a function of one body's pose (they vary by
0.1-0.5 cm across the 16 demos of a task), so an oracle can label the states the policy actually reaches.

A push is not a rest pose: the demos withdraw the hand behind the object, close it into a fist and drive it
through the object to where the reward's region is (the closed drawer, a zone), which is fixed in the scene. So
its label is the demos' mean target at the same phase-clock time into the step, in world coordinates. From the
states lh2_unseen's BC policy reaches (it skips the withdrawal, pushes the drawer half-way and drags it back
open: 0 of 25 pushes), that trajectory closed the drawer in 6 of 6 scenes; taken relative to the drawer where
the step began, in 2 of 6 (the policy had moved it before). But the learner does not follow it: it cannot see
where its hand is. For a policy that sees the pushing hand (`TCAConfig.push_hands`), a free push (of a drawer or
a tray, not held) is labelled from where the hand is instead (`PushStroke`), in the corrections and in the demos
(`relabel_pushes`). For such a policy (the push expert) so is every push of an object the arm carries (lh3's cup,
set down and slid to the person: `CarryStroke`); the candidates, which see the hand only through the object, did
not push on those labels either, and keep the demos' (`maptca.train.stages.load_demos`).

A grasp is a trajectory too, relative to the object where the step began (it has not moved yet): the demos come
down over it, close the hand gradually and settle. A cloned grasp that ends 2-3 cm off that pose still counts
(the object rises in the hand), but the lift then shakes the object loose, and the second arm's move and release
fail with it: on lh4's test scenes 20000-20011, the oracle driving the second arm's lift, move and release from
BC's grasps moved and released the pear in 6 and 6 of 12 (on seed 20004 it slipped out of the hand during the
lift); driving its grasp too, in 11 and 10 of 12, and the tray push in 6 (1 without). As corrections in
place of the plain oracle's they helped where BC's grasps were loose and hurt where they were not: one round
per cap (1.5, none), the kept policy on the test scenes, against the same without grasp labels: lh1 0.85
(0.77), lh4 0.751 (0.653; the pear's move 0.80 from 0.44), lh2 0.716 (0.818), lh3 0.564 (0.738; both chains
validated below BC, 0.293 and 0.342, so BC was kept). A grasp label was in 70 % (lh1) and 73 % (lh2) of the
capped corrections. So the grasp-labelling oracle is a chain of its own per cap, beside the plain oracle's
(`DAggerConfig.oracles` ("plain", "grasps")), and the validation chooses; it ranked the two oracles as the
test did on all four tasks.

Where a target takes two objects (two fruits for one bowl), the hand's rest pose is the wrong label for the
second: the demos set it beside the first, and where it lands depends on where the first lies and where it sits
in the hand. A placing oracle ("place", "grasps+place") labels such a step's position in the plane as where the
object is to come to rest (`Placement`, fitted on the demos) plus the object's offset in the hand now, which the
policy env reports as its ``hands`` observation (the policy does not read it: a DAgger expert may see more than
the learner). Where what the target holds does not explain the resting place (`PLACE_MIN_EXPLAINED`), the step
keeps the hand's label; a placing oracle that places no step on a task is the same oracle as its kind without
"place", and its chains are that kind's (not trained twice).

The corrections label only the acting arm's dimensions; the rest of the action is NaN, and BC's loss skips it
(`maptca.train.bc.bc_loss`). Holds and pulls have no oracle: their frames are not labelled, which is why the
demos keep their share of the data (`DAggerConfig.demo_repeat`)."""

from __future__ import annotations

import functools
from collections.abc import Collection, Sequence
from dataclasses import dataclass, replace

import numpy as np

from maptca.policy.action import PER_ARM
from maptca.policy.features import CLOCK_SCALE, active_row, arm_rows, free_push
from maptca.sim.robot import ARMS
from maptca.train.carry import CarryStroke
from maptca.train.demos import DemoEpisode, step_frames

ORACLE_PAS = ("lift", "move", "tilt", "release", "push")   # grasps too where the oracle's kind says so
TRAJECTORY_PAS = ("grasp", "push")   # labelled with the demos' mean trajectory, the others with one pose
PLACE_PAS = ("move", "release")      # carry an object into its target: placed where the oracle's kind says so
# the oracles, by name: what each labels on top of the plain one's steps (`KeyposeOracle.fit`)
ORACLE_KINDS = {"plain": frozenset(), "grasps": frozenset({"grasps"}), "place": frozenset({"place"}),
                "grasps+place": frozenset({"grasps", "place"})}
# a step is placed only where the objects already in its target explain at least this share of the variance of
# where its object comes to rest; elsewhere that place is scatter the hand's rest pose does better without: as an
# expert on the second move and release from BC's policy (12 scenes), placed against the plain label, lh1 (the
# first fruit explains 82 %) released 7 against 0, lh4 (34 %) 6 against 7, lh2 (3 %) 5 against 9
PLACE_MIN_EXPLAINED = 0.5
# a push of a body the arm does not hold (a drawer, a tray), `PushStroke`: the hand within this of the demos' line
# behind the body drives it, its target the demos' offset from the body this much farther on
PUSH_TOL = 0.02           # m
PUSH_LEAD = 0.03          # m
# a demo's stroke: the frames where the body moves at least this fast with the hand closed into the fist (the demos
# drive a drawer 4-6 mm a frame; on lh2 the hand on its way round, still closing, bumped the drawer on in 6 of 16)
PUSH_SPEED = 0.001        # m per frame
PUSH_FIST = 0.95          # closure
HOLD_CLOSURE = 1.0        # a lift, a move or a tilt carries the object: the hand stays closed
OPEN_MARGIN = 0.005       # m: a release opens once the object is this close above the height the demos opened at


@dataclass(frozen=True)
class StepLabel:
    """The oracle's label for one plan step: the arm's target pose is `offset` from the reference body's position
    (or absolute, with no reference), oriented `rotation` (the action's 6-D rotation)."""

    arm: int                 # 0 left, 1 right
    pa: str
    ref_body: int | None     # VA body index: the lifted object (its pose when the lift began) or the target body
    offset: np.ndarray       # (3,) m
    rotation: np.ndarray     # (6,)
    spread: np.ndarray       # (3,) m: the std of the demos' offsets (how much of a function of the pose it is)
    longest: float           # the demos' longest run of the step, as the arm's phase clock (VA units)
    released_body: int | None = None   # a release: the object let go, whose height sets the closure
    open_height: float = 0.0           # a release: the object's height above the reference where the demos opened
    # a grasp or a push: (L, PER_ARM) the demos' mean action at each frame of the step, its position relative to
    # the reference body where the step began (world with no reference)
    trajectory: np.ndarray | None = None
    place: "Placement | None" = None   # a move or a release of a placing oracle: where its object goes
    # a push labelled from where the hand is instead: a free push's `PushStroke`, a carried object's `CarryStroke`
    stroke: "PushStroke | CarryStroke | None" = None


@dataclass(frozen=True)
class PushStroke:
    """How the demos' hand pushes a body it does not hold (a drawer, a tray), as a function of where the hand is
    relative to the body (`label`): up and over to behind it, down to the push height, then through it.

    Why: the push's trajectory label, read at the phase clock's time, is a path in the world, and the hand that
    follows it has to be where the demos' was. The cloned policy is not: after lh2's second release its hand is
    still in the drawer when the push begins, and the trajectory (then its end, past the demos' stroke) draws it
    back through the handle, dragging the drawer open (0 of 18 pushes it reached). The demos' own pushes are
    scripted this way (`maptca.teleop.scripted`): from where the hand is, not from the clock.

    Positions are relative to the body, in its push frame: along `direction`, across it, and up."""

    body: int                # VA index of the pushed body
    offset: np.ndarray       # (3,) m: the demos' mean target minus the body's position over their strokes
    direction: np.ndarray    # (3,) unit, horizontal: the demos' mean direction of the body's travel
    approach: np.ndarray     # (3,) m: where the demos' fist comes down behind the body, relative to it
    clearance: float         # m: how far above `approach` the demos' fist came over
    rotation: np.ndarray     # (6,) the demos' mean rotation over their strokes
    closure: float

    def _frame(self, v: np.ndarray) -> np.ndarray:
        """(along, across, up) of a relative position."""
        u = self.direction
        return np.array([v[0] * u[0] + v[1] * u[1], -v[0] * u[1] + v[1] * u[0], v[2]])

    @functools.cached_property
    def _approach_offset(self) -> tuple[np.ndarray, np.ndarray]:
        """`approach` and `offset` in the push frame (fixed: `label` runs on every labelled frame)."""
        return self._frame(self.approach), self._frame(self.offset)

    def label(self, va: np.ndarray, hand: np.ndarray) -> np.ndarray:
        """The hand's target (3,) in the world, for the VA frame `va` and the hand's position `hand` (3,)."""
        body = _body_xyz(va, self.body)
        h, (a, c) = self._frame(hand - body), self._approach_offset
        behind = h[0] <= c[0] + PUSH_TOL and abs(h[1] - a[1]) <= PUSH_TOL
        if behind and abs(h[2] - a[2]) <= PUSH_TOL:       # at the push height behind the body: through it
            return body + self.offset + PUSH_LEAD * self.direction
        if behind:                                          # behind it, above or below: to where the fist comes down
            return body + self.approach
        over = a[2] + self.clearance
        if h[2] < over - PUSH_TOL:                          # in front of it or beside it, low: straight up first
            return np.array([hand[0], hand[1], body[2] + over])
        return body + self.approach + np.array([0.0, 0.0, self.clearance])   # up: over to behind it

    def action(self, va: np.ndarray, hand: np.ndarray) -> np.ndarray:
        """The arm's whole label (PER_ARM,): `label`'s target, the stroke's rotation and closure."""
        return np.concatenate([self.label(va, hand), self.rotation, [self.closure]])

    @classmethod
    def fit(cls, body: int, runs: Sequence[tuple[np.ndarray, np.ndarray]]) -> "PushStroke | None":
        """From each demo's (VA frames, actions of the arm) over the push step. Its stroke is the frames where the
        body moves at least `PUSH_SPEED` in the plane with the fist closed (closure at least `PUSH_FIST`); its
        approach the lowest of the fist's targets before the stroke, and the clearance how much higher the
        highest of them was. None where no demo has both."""
        offsets, actions, travel, approaches, clearances = [], [], [], [], []
        for va, act in runs:
            pos = _body_xyz(va, body)
            fist = act[:, PER_ARM - 1] >= PUSH_FIST
            moved = np.append(np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1) >= PUSH_SPEED, False) & fist
            before = fist & (np.arange(len(act)) < (np.argmax(moved) if moved.any() else 0))
            if not moved.any() or not before.any():
                continue
            offsets.append(act[moved, :3] - pos[moved])
            actions.append(act[moved])
            d = (pos[-1] - pos[0]) * np.array([1.0, 1.0, 0.0])
            travel.append(d / max(np.linalg.norm(d), 1e-9))
            low = np.flatnonzero(before)[np.argmin(act[before, 2])]
            approaches.append(act[low, :3] - pos[low])
            clearances.append(act[before, 2].max() - act[low, 2])
        if not offsets:
            return None
        direction = np.mean(travel, 0)
        act = np.concatenate(actions)
        return cls(body, np.concatenate(offsets).mean(0), direction / max(np.linalg.norm(direction), 1e-9),
                   np.mean(approaches, 0), float(np.mean(clearances)), act[:, 3:PER_ARM - 1].mean(0),
                   float(act[:, PER_ARM - 1].mean()))


def fit_strokes(episodes: Sequence[DemoEpisode], steps: Sequence, bodies: Sequence[str]) -> dict[int, PushStroke]:
    """Per free push of the plan (`free_push`) whose body the VA observes (`bodies`), its `PushStroke`, fitted on
    the demos' own frames of the step (before `relabel_pushes`)."""
    rows = arm_rows([s.arm for s in steps])
    index = {b: i for i, b in enumerate(bodies)}
    out = {}
    for i, s in enumerate(steps):
        if not free_push(steps, i) or s.body not in index:
            continue
        k = ARMS.index(s.arm)
        runs = []
        for e in episodes:
            active = step_frames(e, rows[s.arm], i)
            if len(active):
                runs.append((e.va[active], e.action[active, k * PER_ARM:(k + 1) * PER_ARM]))
        if (stroke := PushStroke.fit(index[s.body], runs)) is not None:
            out[i] = stroke
    return out


def relabel_pushes(episodes: Sequence[DemoEpisode], steps: Sequence, strokes: dict[int, "PushStroke | CarryStroke"]
                   ) -> list[DemoEpisode]:
    """The episodes with each frame of a stroked push (`strokes`, by plan step: a free push's `PushStroke`, a
    carried object's `CarryStroke`) labelled as the oracle labels it, from where the frame's hand is
    (`DemoEpisode.hands`): a waypoint ahead of the hand. Why: a push's frame targets are a smooth path a
    centimetre ahead of the hand, and a policy that sees its hand (or the object in it) learns "target = here"
    from them (lh2, the hand in the VA and the oracle's labels as the corrections: the hand stayed in the drawer, 0
    of 12 pushes it reached; with its demos relabelled too, 10 of 12, README)."""
    rows = arm_rows([s.arm for s in steps])
    out = []
    for e in episodes:
        action = e.action.copy()
        for i, stroke in strokes.items():
            k = ARMS.index(steps[i].arm)
            for t in step_frames(e, rows[steps[i].arm], i):
                if (label := stroke.action(e.va[t], e.hands[t, k])) is not None:   # (a carried object: held)
                    action[t, k * PER_ARM:(k + 1) * PER_ARM] = label
        out.append(replace(e, action=action))
    return out


@dataclass(frozen=True)
class Placement:
    """Where a move or a release brings its object, in the plane, relative to the target (the world where the VA
    does not observe it): an affine function of where the objects released earlier into the same target lie,
    fitted by least squares on the demos' last frames, where every object has come to rest (the last that show
    them: `hide_pushed`). (Fitted at the step's end instead, a move's last frame or the frame a release opens at,
    the demos hold the second fruit at one place to 0.1-0.4 cm, over the first, and it rolls into place beside
    it: as an expert that label released lh1's second fruit in 2 of 12 scenes, against 7 for the resting place.)

    Why: with two fruits for one bowl, the demos set the second beside the first (7.4-8.9 cm from it), and
    where the second lands depends on where the first lies and on where the fruit sits in the hand, not on where
    the hand goes (its target varies 0.1-0.2 cm across lh1's demos). A hand label held the second fruit over the
    first, and it rolled out of the bowl on release; this one, as an expert driving lh1's second move and release
    from BC's policy, released it in 7 of 12 scenes against 0 (README)."""

    body: int                # VA index of the object carried
    others: tuple[int, ...]  # VA indices of the objects released earlier into the same target (may be none)
    mean: np.ndarray         # (2 len(others),) their mean xy over the demos, relative to the target
    coef: np.ndarray         # (1 + 2 len(others), 2): object xy = [1, others xy - mean] @ coef
    residual: np.ndarray     # (2,) m: the std of the fit's residual over the demos (against `spread`)
    spread: np.ndarray       # (2,) m: the std of the object's xy over the demos

    @property
    def explained(self) -> float:
        """The share of the variance of the object's xy over the demos that the other objects' explain."""
        return float(1.0 - (self.residual ** 2).sum() / max((self.spread ** 2).sum(), 1e-12))

    def destination(self, va: np.ndarray, origin: np.ndarray) -> np.ndarray:
        """The object's xy for a VA frame, `origin` the target's xy in it."""
        x = np.concatenate([[1.0], *(_body_xyz(va, b)[:2] - origin for b in self.others)])
        x[1:] -= self.mean
        return origin + x @ self.coef

    @classmethod
    def fit(cls, body: int, others: Sequence[int], frames: Sequence[np.ndarray], origins: Sequence[np.ndarray]
            ) -> "Placement":
        """From the demos' VA frames at the step's end and the target's xy in each."""
        y = np.array([_body_xyz(f, body)[:2] - o for f, o in zip(frames, origins)])
        x = np.array([[c for b in others for c in _body_xyz(f, b)[:2] - o] for f, o in zip(frames, origins)]
                     ).reshape(len(y), 2 * len(others))
        mean = x.mean(0)
        design = np.concatenate([np.ones((len(y), 1)), x - mean], 1)
        coef = np.linalg.lstsq(design, y, rcond=None)[0]
        return cls(body, tuple(others), mean, coef, (y - design @ coef).std(0), y.std(0))


def _body_xyz(va: np.ndarray, body: int) -> np.ndarray:
    """The position of VA body `body` in a VA frame (F,) (`maptca.policy.features.VAFeatures`: 7 per body first)."""
    return va[..., 7 * body:7 * body + 3]


def _clock(va: np.ndarray, n_bodies: int, arm: int) -> np.ndarray:
    """Arm `arm`'s phase clock in VA frames (..., F): after the bodies' poses and the time."""
    return va[..., 7 * n_bodies + 1 + arm]


class KeyposeOracle:
    """Per plan step of a lift, move, tilt or release, the pose the demos rest at, relative to the step's body;
    per push, the demos' mean trajectory."""

    def __init__(self, labels: dict[int, StepLabel], steps: Sequence, n_bodies: int, kind: str = "plain"):
        self.labels = labels
        self.kind = kind
        self.rows = arm_rows([s.arm for s in steps])
        self.n_bodies = n_bodies

    @classmethod
    def fit(cls, episodes: Sequence[DemoEpisode], steps: Sequence, bodies: Sequence[str],
            kind: str = "plain", strokes: dict[int, "PushStroke"] | None = None,
            leave: Collection[int] = ()) -> "KeyposeOracle":
        """From demo episodes whose actions are the relabelled goals (`maptca.train.demos.relabel_goals`): the
        label of a step's first frame is where the arm comes to rest, as an offset from the lifted object where
        the lift began, or from the move's, tilt's or release's target body (absolute when the target is not
        observed). A grasp's or a push's label is the mean over the demos of the arm's action (pose and closure)
        at each frame of the step, a demo shorter than the longest holding its last, a grasp's position relative
        to the object where the step began and a push's in the world; its `offset` and `rotation` are the end's.

        Args:
            steps: the plan steps (`maptca.sim.plans.PAStep`: arm, pa, body, target).
            bodies: the VA's body names, in order.
            kind: of `ORACLE_KINDS`: "grasps" labels the grasps too (see the module's docstring: it helps on some
                tasks only); "place" labels a move's and a release's position in the plane by where its object
                goes (`Placement`) instead of where the hand went.
            leave: plan rows left unlabelled (their frames then come from the demos alone): the releases into a
                tray or a drawer (`DAggerConfig.demo_releases`). This oracle's release opens the hand
                where the object is low enough; the demos' let-go there opens it part-way, rises and then opens
                fully (`ScriptedOperator._let_go`), and the labels of the two contradict each other: on lh4 the
                chains released the second fruit far more often without the oracle's (docs/experiments.md,
                "Gentle releases left to the demos").
        """
        if kind not in ORACLE_KINDS:
            raise ValueError(f"KeyposeOracle.fit: kind must be one of {sorted(ORACLE_KINDS)}; got {kind!r}")
        rows = arm_rows([s.arm for s in steps])
        index = {b: i for i, b in enumerate(bodies)}
        labels = {}
        labelled = (*ORACLE_PAS, "grasp") if "grasps" in ORACLE_KINDS[kind] else ORACLE_PAS
        placing = "place" in ORACLE_KINDS[kind]
        # where the objects came to rest: each demo's last frame that shows them (`hide_pushed` hides a tail)
        rest = [e.va[np.flatnonzero(np.isfinite(e.va).all(axis=1))[-1]] for e in episodes] if placing else []
        for i, s in enumerate(steps):
            if s.pa not in labelled or i in leave:
                continue
            k = ARMS.index(s.arm)
            if s.pa == "push":   # driven to where the reward's region is, fixed in the scene
                ref = None
            else:                # a grasp and a lift are about the object, the others about their target
                ref = index.get(s.body) if s.pa in ("grasp", "lift") else index.get(s.target)
            offsets, rotations, opened, runs, longest = [], [], [], [], 0.0
            ends, end_origins = [], []   # a placed step: the VA frame at its end, the target's xy in it
            for d, e in enumerate(episodes):
                active = step_frames(e, rows[s.arm], i)
                if not len(active):
                    continue
                t0 = active[0]
                longest = max(longest, float(_clock(e.va[active], len(bodies), k).max()))
                origin = _body_xyz(e.va[t0], ref) if ref is not None else np.zeros(3)
                run = e.action[active, k * PER_ARM:(k + 1) * PER_ARM].copy()
                run[:, :3] -= origin
                runs.append(run)
                label = e.action[t0, k * PER_ARM:k * PER_ARM + PER_ARM - 1]
                offsets.append(label[:3] - origin)
                rotations.append(label[3:])
                if s.pa == "release":
                    opening = active[e.action[active, k * PER_ARM + PER_ARM - 1] < 0.95]
                    if len(opening):
                        opened.append(_body_xyz(e.va[opening[0]], index[s.body])[2] - origin[2])
                if placing and s.pa in PLACE_PAS:
                    ends.append(rest[d])
                    end_origins.append(_body_xyz(rest[d], ref)[:2] if ref is not None else np.zeros(2))
            if not offsets:
                raise ValueError(f"KeyposeOracle: plan step {i} ({s.arm} {s.pa} {s.body}) is active in no demo")
            if s.pa == "release" and not opened:
                raise ValueError(f"KeyposeOracle: plan step {i} ({s.arm} release {s.body}) opens the hand in no demo")
            if s.pa in TRAJECTORY_PAS:
                n = max(len(r) for r in runs)
                padded = np.stack([np.concatenate([r, np.repeat(r[-1:], n - len(r), 0)]) for r in runs])
                trajectory = padded.mean(0)
                stroke = (strokes or {}).get(i) if s.pa == "push" else None
                labels[i] = StepLabel(k, s.pa, ref, trajectory[-1, :3], trajectory[-1, 3:PER_ARM - 1],
                                      padded[:, :, :3].std(0).max(0), longest, trajectory=trajectory,
                                      stroke=stroke)
                continue
            place = None
            if placing and s.pa in PLACE_PAS:
                # the objects already released into this target by earlier steps, whichever arm released them
                others = list(dict.fromkeys(index[p.body] for p in steps[:i] if p.pa == "release"
                                            and p.target == s.target and p.body != s.body))
                fitted = Placement.fit(index[s.body], others, ends, end_origins) if others else None
                place = fitted if fitted is not None and fitted.explained >= PLACE_MIN_EXPLAINED else None
            labels[i] = StepLabel(k, s.pa, ref, np.mean(offsets, 0), np.mean(rotations, 0), np.std(offsets, 0),
                                  longest, index[s.body] if s.pa == "release" else None,
                                  float(np.mean(opened)) if opened else 0.0, place=place)
        return cls(labels, steps, len(bodies), kind)

    @property
    def identity(self) -> str:
        """What the oracle labels, for the run keys of the corrections and the trainings on them: its plan
        steps and how each is labelled (the labels' values follow from the demos, which the keys hold)."""
        def how(lab: StepLabel) -> str:
            return ("~trajectory" if lab.trajectory is not None else "") + \
                (f"~place{list(lab.place.others)}" if lab.place is not None else "") + \
                ("" if lab.stroke is None else "~stroke" if isinstance(lab.stroke, PushStroke) else "~carry")

        return ",".join(f"{i}:{lab.pa}{how(lab)}" for i, lab in sorted(self.labels.items()))

    def label(self, va: np.ndarray, progress: np.ndarray, anchors: dict[int, np.ndarray],
              stall_factor: float | None = None, hands: np.ndarray | None = None) -> np.ndarray | None:
        """The action label (A,) of one frame (va (F,), the latest VA frame; progress (S, 3)), NaN where the oracle
        has nothing to say; None when no arm is on a step it labels.

        `anchors`: per step, the reference body's position when the step began (`anchor`); a lift's object
        moves with the hand, so its label stays where the lift started. An arm that has been on its step longer
        than `stall_factor` times the demos' longest run of it is not labelled (stalled; None: no cap).
        `hands` (2, 3): each hand's grasp-site position (the policy env's ``hands``), which a placed step needs:
        the hand goes where its object is to go plus where the object sits in the hand now."""
        out = np.full(len(ARMS) * PER_ARM, np.nan)
        labelled = False
        for arm, rows in self.rows.items():
            i = active_row(progress, rows)
            if i not in self.labels:
                continue
            lab = self.labels[i]
            k = lab.arm
            clock = _clock(va, self.n_bodies, k)
            if stall_factor is not None and clock > stall_factor * lab.longest:
                continue
            if lab.stroke is not None:   # from where the hand is
                if hands is None:
                    raise ValueError(f"KeyposeOracle.label: plan step {i} (push) is stroked: it needs `hands`")
                if (stroked := lab.stroke.action(va, hands[k])) is not None:   # None: a carried object dropped
                    out[k * PER_ARM:(k + 1) * PER_ARM] = stroked
                    labelled = True
                continue
            if lab.trajectory is not None:   # the demos' mean action as far into the step
                out[k * PER_ARM:(k + 1) * PER_ARM] = lab.trajectory[min(int(round(clock * CLOCK_SCALE)),
                                                                        len(lab.trajectory) - 1)]
                if lab.ref_body is not None:
                    out[k * PER_ARM:k * PER_ARM + 3] += anchors[i]
                labelled = True
                continue
            if lab.pa == "release":
                origin = _body_xyz(va, lab.ref_body) if lab.ref_body is not None else np.zeros(3)
                height = _body_xyz(va, lab.released_body)[2] - origin[2]
                closure = 1.0 if height > lab.open_height + OPEN_MARGIN else 0.0
            else:
                origin, closure = anchors[i], HOLD_CLOSURE
            out[k * PER_ARM:k * PER_ARM + 3] = origin + lab.offset
            if lab.place is not None:
                if hands is None:
                    raise ValueError(f"KeyposeOracle.label: plan step {i} ({lab.pa}) is placed: it needs `hands`")
                target = _body_xyz(va, lab.ref_body)[:2] if lab.ref_body is not None else np.zeros(2)
                out[k * PER_ARM:k * PER_ARM + 2] = lab.place.destination(va, target) + \
                    (hands[k, :2] - _body_xyz(va, lab.place.body)[:2])
            out[k * PER_ARM + 3:(k + 1) * PER_ARM - 1] = lab.rotation
            out[(k + 1) * PER_ARM - 1] = closure
            labelled = True
        return out if labelled else None

    def anchor(self, step: int | None, va: np.ndarray) -> np.ndarray | None:
        """The reference position a grasp, lift or move keeps for its whole step, read at its first frame."""
        lab = self.labels.get(step)
        if lab is None or lab.pa == "release" or (lab.trajectory is not None and lab.ref_body is None):
            return None
        return _body_xyz(va, lab.ref_body).copy() if lab.ref_body is not None else np.zeros(3)
