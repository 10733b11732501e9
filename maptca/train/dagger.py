"""DAgger with a keypose oracle: the BC policy drives new scenes, and the frames where an arm lifts, moves, tilts
or releases are labelled with the pose the demos rest at for that step, taken relative to the body the step is
about; the frames of a grasp or a push with the demos' mean trajectory of the step at the same time into it. BC
is then retrained from fresh weights on the demos plus these corrections.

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
(`relabel_pushes`).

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
demos keep their share of the data (`DAggerConfig.demo_repeat`).

An arm stalled on a step (its phase clock past a stall cap times the demos' longest run of that step) is not
labelled either: a stalled move yields a near-copy every kept frame until the horizon. On lh2 seed 1 that flood
was 70 % of the corrections and the retrained policy lost both grasps (average PA success 0.30 against BC's 0.54;
with the cap 1.5, 0.62). The cap is not better everywhere: on lh3 seed 0 it keeps the cup's stalled move and tilt
untaught (validation 0.52 with the cap, 0.702 without). So each cap of `DAggerConfig.stall_factors` (None: no
cap) is a chain of its own: its rounds collect and train on their own corrections, and the validation below picks
among every chain's rounds and BC.

A retrained policy can still come out worse than BC: closed-loop success swings between trainings (lh3's
grasps fell to 0.48 in one retraining, from 1.0), so the policy of every round, BC's included, is run on
`DAggerConfig.val_episodes` validation scenes and the best one is kept (`select_round`; DAgger's "best policy
on validation", Ross et al. 2011). The validation scenes are neither the evaluation's nor any round's."""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from maptca.eval.rollout import best_on_validation, env_actions, evaluate_policy
from maptca.policy.action import PER_ARM
from maptca.policy.features import CLOCK_SCALE, WindowBuffer, active_row, arm_rows, free_push, pushing_hand
from maptca.policy.ensemble import COMBINE_RULES, TCAEnsemble
from maptca.policy.runtime import PolicyEnvSpec
from maptca.policy.tca import TCAPolicy
from maptca.sim.robot import ARMS
from maptca.sim.vector import VectorEnv
from maptca.train.bc import BCConfig, BCResult, train_bc
from maptca.train.checkpoint import resume_state, save_atomic, training_state
from maptca.train.demos import DemoEpisode, Samples, step_frames

log = logging.getLogger(__name__)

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


@dataclass
class DAggerConfig:
    """Rounds of keypose-oracle corrections after BC (0: plain BC)."""

    rounds: int = 0
    episodes: int = 48        # scenes the policy drives per round
    num_envs: int = 24        # of them at a time
    stride: int = 2           # every stride-th frame of a labelled step is kept (neighbours are near copies)
    demo_repeat: int = 2      # each demo sample counts this many times in the retraining set
    seed0: int = 10_000       # round r's scenes: seeds seed0 + 1000 (r - 1), ... (apart from the evaluation's 20000s)
    # the stall caps, one chain of rounds each: an arm is labelled until it has been on its step this many times
    # the demos' longest run of it (None: always)
    stall_factors: tuple[float | None, ...] = (1.5,)
    # the oracles, one chain per cap each (`ORACLE_KINDS`): "plain"; "grasps" labels the grasps too; "place" puts
    # a carried object where the demos put it beside what its target already holds; "grasps+place" both
    oracles: tuple[str, ...] = ("plain",)
    val_episodes: int = 25    # validation scenes each round's policy runs to pick the best (0: keep the last)
    val_seed0: int = 30_000   # their seeds: val_seed0, ... (apart from the rounds' and the evaluation's)
    # the checkpoint's choice: the val_top best candidates on those scenes run val_more_episodes more (the next
    # seeds), and the best on all of them is kept (0: the best on val_episodes)
    val_top: int = 0
    val_more_episodes: int = 75
    # then, for each k here, the ensemble of the k best of those (`TCAEnsemble`, its commands combined by
    # val_ensemble_combine) runs the same scenes and is the checkpoint if it scores above the best single (): none)
    val_ensemble_sizes: tuple[int, ...] = ()
    val_ensemble_combine: str = "mean"   # how they combine their commands (`TCAEnsemble`: "mean" or "medoid")

    def __post_init__(self):
        if self.rounds < 0:
            raise ValueError(f"DAggerConfig.rounds must be >= 0; got {self.rounds!r}")
        for name in ("val_episodes", "val_top", "val_more_episodes"):
            if getattr(self, name) < 0:
                raise ValueError(f"DAggerConfig.{name} must be >= 0; got {getattr(self, name)!r}")
        if self.val_top and not (self.val_episodes and self.val_more_episodes):
            raise ValueError(f"DAggerConfig.val_top {self.val_top!r} needs validation scenes to rank the candidates "
                             f"and more to score the best on; got val_episodes {self.val_episodes!r}, "
                             f"val_more_episodes {self.val_more_episodes!r}")
        if not isinstance(self.val_ensemble_sizes, (list, tuple)):
            raise ValueError("DAggerConfig.val_ensemble_sizes must be a list or tuple; got "
                             f"{self.val_ensemble_sizes!r}")
        self.val_ensemble_sizes = tuple(self.val_ensemble_sizes)
        bad = [k for k in self.val_ensemble_sizes if not (isinstance(k, int) and 2 <= k <= self.val_top)]
        if bad or len(set(self.val_ensemble_sizes)) < len(self.val_ensemble_sizes):
            raise ValueError(f"DAggerConfig.val_ensemble_sizes must be distinct member counts from 2 to val_top "
                             f"({self.val_top!r}: the ensembles are of the re-validated candidates); got "
                             f"{list(self.val_ensemble_sizes)!r}")
        if self.val_ensemble_combine not in COMBINE_RULES:
            raise ValueError(f"DAggerConfig.val_ensemble_combine must be one of {COMBINE_RULES}; got "
                             f"{self.val_ensemble_combine!r}")
        for name in ("episodes", "num_envs", "stride", "demo_repeat"):
            if getattr(self, name) < 1:
                raise ValueError(f"DAggerConfig.{name} must be >= 1; got {getattr(self, name)!r}")
        for name in ("stall_factors", "oracles"):   # (a bare value would be a TypeError deep in tuple())
            if not isinstance(getattr(self, name), (list, tuple)):
                raise ValueError(f"DAggerConfig.{name} must be a list or tuple; got {getattr(self, name)!r}")
        self.stall_factors = tuple(self.stall_factors)
        if not self.stall_factors:
            raise ValueError("DAggerConfig.stall_factors must name at least one cap; got ()")
        for cap in self.stall_factors:
            if cap is not None and not cap > 0:
                raise ValueError(f"DAggerConfig.stall_factors: a cap must be > 0 or None (no cap); got {cap!r}")
        if len(set(self.stall_factors)) < len(self.stall_factors):
            raise ValueError(f"DAggerConfig.stall_factors has a cap twice: {self.stall_factors!r}")
        self.oracles = tuple(self.oracles)
        if not self.oracles or any(o not in ORACLE_KINDS for o in self.oracles) \
                or len(set(self.oracles)) < len(self.oracles):
            raise ValueError(f"DAggerConfig.oracles must name oracles of {sorted(ORACLE_KINDS)}, each once; "
                             f"got {self.oracles!r}")

    @property
    def chains(self) -> list[tuple[float | None, str]]:
        """Every chain's (stall cap, oracle), in the validation's tie order: the oracles in `oracles`' order, each
        with the caps in `stall_factors`' order."""
        return [(cap, oracle) for oracle in self.oracles for cap in self.stall_factors]

    def seeds(self, round_: int) -> list[int]:
        """The scenes of DAgger round `round_` (1, 2, ...)."""
        start = self.seed0 + 1000 * (round_ - 1)
        return list(range(start, start + self.episodes))

    @property
    def val_seeds(self) -> list[int]:
        """The validation scenes every candidate runs."""
        return list(range(self.val_seed0, self.val_seed0 + self.val_episodes))

    @property
    def more_val_seeds(self) -> list[int]:
        """The further validation scenes the `val_top` best candidates run."""
        start = self.val_seed0 + self.val_episodes
        return list(range(start, start + self.val_more_episodes))

    def training_fields(self) -> dict:
        """The fields the trainings depend on (a run key's part): the validation only picks among them."""
        return {k: v for k, v in asdict(self).items() if not k.startswith("val_")}

    def chain_fields(self, cap: float | None) -> dict:
        """The fields one chain's corrections and trainings depend on (its run keys' part): the training fields
        with its cap as `stall_factor`, less `rounds`: round r depends on rounds 1..r only, so adding a round
        trains only the new one."""
        # (what the oracle labels is in the round keys through `KeyposeOracle.identity`)
        fields = {k: v for k, v in self.training_fields().items()
                  if k not in ("rounds", "stall_factors", "oracles")}
        return {**fields, "stall_factor": cap}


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
    stroke: "PushStroke | None" = None   # a free push, labelled from where the hand is instead (`PushStroke`)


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


def relabel_pushes(episodes: Sequence[DemoEpisode], steps: Sequence, strokes: dict[int, PushStroke]
                   ) -> list[DemoEpisode]:
    """The episodes with each frame of a stroked push (`strokes`, by plan step) labelled as the oracle labels it,
    from the hand the frame shows (`pushing_hand`; the frames must be built with `push_rows`): a waypoint, held
    until the hand is there. Why: a push's frame targets are a smooth path a centimetre ahead of the hand, and a
    policy that sees its hand learns "target = here" from them (lh2, the hand in the VA and the oracle's labels as
    the corrections: the hand stayed in the drawer, 0 of 12 pushes it reached; with its demos relabelled too, 10 of
    12, README)."""
    rows = arm_rows([s.arm for s in steps])
    out = []
    for e in episodes:
        action = e.action.copy()
        for i, stroke in strokes.items():
            k = ARMS.index(steps[i].arm)
            for t in step_frames(e, rows[steps[i].arm], i):
                action[t, k * PER_ARM:(k + 1) * PER_ARM] = stroke.action(e.va[t], pushing_hand(e.va[t], k))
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
            kind: str = "plain", strokes: dict[int, "PushStroke"] | None = None) -> "KeyposeOracle":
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
            if s.pa not in labelled:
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
                ("~stroke" if lab.stroke is not None else "")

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
                out[k * PER_ARM:(k + 1) * PER_ARM] = lab.stroke.action(va, hands[k])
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


@torch.inference_mode()
def collect_corrections(policy: TCAPolicy, spec: PolicyEnvSpec, oracle: KeyposeOracle, seeds: Sequence[int],
                        num_envs: int, stride: int, stall_factor: float | None = None,
                        num_workers: int | None = None, progress: bool = True) -> Samples:
    """Runs the policy (its Gaussian's mean) for one episode per seed, `num_envs` at a time, and keeps every
    `stride`-th frame where the oracle labels an arm (one not stalled past `stall_factor`, `KeyposeOracle.label`):
    the window the policy saw, the plan progress, R_LLM(o_t) and the oracle's label (NaN where it has none)."""
    policy.eval()
    device = next(policy.parameters()).device
    W = policy.config.window
    kept: list[tuple] = []
    with VectorEnv(spec, num_envs, num_workers) as venv:
        for b in tqdm(range(0, len(seeds), num_envs), desc="DAgger rollouts", leave=False, disable=not progress):
            batch = list(seeds[b:b + num_envs])
            n = len(batch)
            padded = batch + [max(seeds) + 1 + i for i in range(num_envs - n)]   # spare envs: not labelled
            obs, _ = venv.reset(seed=padded)
            win = WindowBuffer(obs["va"], W)
            va = win.buf
            finished = np.zeros(num_envs, bool)
            finished[n:] = True
            current: list[dict[str, int | None]] = [{} for _ in range(num_envs)]   # arm -> its active step
            anchors: list[dict[int, np.ndarray]] = [{} for _ in range(num_envs)]
            t = 0
            while not finished.all():
                action = env_actions(policy, va, obs["progress"], obs["r_now"][:, 0], device)
                for j in np.flatnonzero(~finished):
                    frame, prog = va[j, -1], obs["progress"][j]
                    for arm, rows in oracle.rows.items():
                        i = active_row(prog, rows)
                        if i != current[j].get(arm):
                            current[j][arm] = i
                            if (a := oracle.anchor(i, frame)) is not None:
                                anchors[j][i] = a
                    if t % stride:   # (the anchors above follow every frame; only kept frames need a label)
                        continue
                    label = oracle.label(frame, prog, anchors[j], stall_factor, obs["hands"][j])
                    if label is not None:
                        kept.append((va[j].copy(), prog.copy(), float(obs["r_now"][j, 0]), label))
                obs, _, term, trunc, _ = venv.step(action)
                ended = term | trunc
                finished |= ended
                va = win.push(obs["va"], ended)
                t += 1
    if not kept:
        F = va.shape[-1]
        return Samples(torch.zeros(0, W, F), torch.zeros((0, *obs["progress"].shape[1:])), torch.zeros(0),
                       torch.zeros(0, len(ARMS) * PER_ARM))
    cols = list(zip(*kept))
    return Samples(*(torch.tensor(np.array(c), dtype=torch.float32) for c in cols))


def concat(parts: Sequence[Samples]) -> Samples:
    return Samples(*(torch.cat([getattr(p, f) for p in parts]) for f in ("va", "progress", "r_now", "action")))


@dataclass(frozen=True)
class Candidate:
    """One trained policy of `train_with_corrections`: BC's (round 0, no cap) or a chain's round."""

    round: int
    stall_factor: float | None = None
    corrections: int = 0   # the correction samples its training set held
    oracle: str = "plain"
    seed: int | None = None   # the stage's seed where it is a reseeded one's (`run_bc_stage`'s `extra_seeds`)

    @property
    def name(self) -> str:
        name = "bc" if self.round == 0 else f"round{self.round}/{chain_tag(self.stall_factor, self.oracle)}"
        return name if self.seed is None else f"seed{self.seed}/{name}"

    def chain_only(self, dagger: DAggerConfig) -> DAggerConfig:
        """`dagger` with this candidate's chain alone, up to its round (none for BC's): what trains it again."""
        return replace(dagger, rounds=self.round, stall_factors=(self.stall_factor,), oracles=(self.oracle,))


def chain_tag(cap: float | None, oracle: str) -> str:
    """A chain's name in its files and its candidates' names: the cap exactly (repr), so no two caps share one,
    then the oracle's kind, but for the plain one's (whose chains came first and keep their files)."""
    return ("stall-none" if cap is None else f"stall{cap!r}") + ("" if oracle == "plain" else f"-{oracle}")


def train_with_corrections(build: Callable[[], TCAPolicy], demos: Samples, val: Samples, bc: BCConfig,
                           dagger: DAggerConfig, spec: PolicyEnvSpec, oracles: Sequence[KeyposeOracle],
                           work_dir: Path, key: str, chain_keys: dict[float | None, str], metrics=None,
                           on_epoch_end=None, num_workers: int | None = None
                           ) -> tuple[list[TCAPolicy], list[Candidate], BCResult]:
    """BC on the demos, then per chain (`dagger.chains`: a stall cap and an oracle, the one of `oracles` of that
    kind) `dagger.rounds` rounds of: the chain's last policy (BC's first) drives new scenes, the oracle labels
    them under the cap, and a fresh policy (`build()`, the same initial weights) is trained on the demos
    (`demo_repeat` times) plus every round's corrections of the chain so far. A chain whose oracle has an earlier
    chain's identity and cap (a placing oracle that places no step here) is that chain: its candidates are that
    chain's policies, under its own oracle's name, and nothing is trained for it.

    `key` identifies BC's training, which no DAgger field changes; `chain_keys[cap]` a chain's (its inputs with
    `dagger.chain_fields(cap)`), to which the round and the oracle's identity are added. Every training
    resumes from its own state file in `work_dir`, and each round's corrections are kept there, so an interrupted
    run resumes where it stopped. Returns every policy (BC's first, then each chain's rounds in order), what each
    is (`Candidate`), and the history (every training's epochs in one list, numbered on; a row's `dagger_round`,
    `dagger_stall` and `dagger_oracle` say which training it belongs to)."""
    by_kind = {o.kind: o for o in oracles}
    chain_runs: dict[tuple[float | None, str], list[tuple[TCAPolicy, Candidate]]] = {}   # (cap, oracle identity)
    missing = [kind for kind in dagger.oracles if kind not in by_kind]
    if missing:
        raise ValueError(f"train_with_corrections: DAggerConfig.oracles names {missing}, but `oracles` holds "
                         f"{sorted(by_kind)}")
    history: list[dict[str, float]] = []
    resumed = 0   # the global epoch the last resumed training went on from (0: nothing resumed)

    def train(train_set: Samples, state: str, round_key: str, candidate: Candidate) -> TCAPolicy:
        nonlocal resumed
        policy = build()
        offset = len(history)
        sink = None if metrics is None else (lambda row, epoch: metrics(row, offset + epoch))
        done = None if on_epoch_end is None else (lambda epoch: on_epoch_end(offset + epoch))
        result = train_bc(policy, train_set, val, bc, work_dir / state, round_key, metrics=sink, on_epoch_end=done)
        if result.resumed_from_epoch:
            resumed = offset + result.resumed_from_epoch
        history.extend({**row, "epoch": offset + row["epoch"], "dagger_round": candidate.round,
                        "dagger_stall": candidate.stall_factor, "dagger_oracle": candidate.oracle,
                        "train_samples": len(train_set)}
                       for row in result.history)
        return policy

    bc_policy = train(demos, "training_state_round0.pt", f"{key}/round0", Candidate(0))
    policies, candidates = [bc_policy], [Candidate(0)]
    for cap, kind in dagger.chains:
        oracle = by_kind[kind]
        same = chain_runs.get((cap, oracle.identity))
        if same is not None:   # this oracle labels what an earlier chain's did on this task: its rounds are theirs
            log.info("DAgger: the %s oracle labels as the %s one here; chain %s is chain %s", kind,
                     same[0][1].oracle, chain_tag(cap, kind), chain_tag(cap, same[0][1].oracle))
            for policy, candidate in same:
                policies.append(policy)
                candidates.append(replace(candidate, oracle=kind))
            continue
        chain_runs[cap, oracle.identity] = runs = []
        # every oracle's chains have files of their own: dropping one leaves the others' as they were
        tag = chain_tag(cap, kind)
        driver, corrections = bc_policy, []
        for r in range(1, dagger.rounds + 1):
            # a round's corrections, and so its training, depend on what the oracle labels; BC's does not
            round_key = f"{chain_keys[cap]}/round{r}/{oracle.identity}"
            corrections.append(_round_corrections(driver, spec, oracle, dagger, r, cap, tag, work_dir, round_key,
                                                  num_workers))
            candidate = Candidate(r, cap, sum(len(c) for c in corrections), kind)
            driver = train(concat([demos] * dagger.demo_repeat + corrections), f"training_state_round{r}_{tag}.pt",
                           round_key, candidate)
            policies.append(driver)
            candidates.append(candidate)
            runs.append((driver, candidate))
    return policies, candidates, BCResult(history, resumed)


def select_round(policies: Sequence[TCAPolicy], spec: PolicyEnvSpec, dagger: DAggerConfig,
                 cache_dir: Path | None = None, num_workers: int | None = None,
                 scored: Sequence[float] = ()) -> tuple[int, list[float]]:
    """The index of the policy (of `train_with_corrections`'s) with the highest average PA success on the
    validation scenes, the earliest of a tie (BC, then the chains in `DAggerConfig.chains`' order: the oracles
    in `DAggerConfig.oracles`' order, the capped chains, with fewer corrections, first), and every policy's score; the
    last policy, and no scores, with `val_episodes` 0. `scored`: the scores of the first policies, already
    validated (only the rest run)."""
    if not dagger.val_episodes or len(policies) == 1:
        return len(policies) - 1, []
    scores = list(scored) + best_on_validation(policies[len(scored):], spec, dagger.val_seeds, dagger.num_envs,
                                               num_workers, cache_dir)[1]
    best = int(np.argmax(scores))
    log.info("DAgger validation (%d scenes): average PA success %s; policy %d kept", dagger.val_episodes,
             " / ".join(f"{s:.3f}" for s in scores), best)
    return best, scores


def revalidate_top(policies: Sequence[TCAPolicy], scores: Sequence[float], spec: PolicyEnvSpec,
                   dagger: DAggerConfig, cache_dir: Path | None = None, num_workers: int | None = None
                   ) -> tuple[int, dict[int, float]]:
    """The best of the `dagger.val_top` best candidates on the validation scenes (`scores`, distinct weights
    only) on those and `dagger.more_val_seeds` together, and those candidates' scores on all of them (index ->
    average PA success, weighted by scenes); the earliest of a tie.

    Why: the best of 9-11 candidates on 25 scenes is partly the luckiest, since one candidate's score there has
    a standard error of 0.03-0.05 and the candidates differ by about as much; scored on 100 scenes the first
    three are ranked about twice as finely (docs/experiments.md, "Re-validating the best candidates")."""
    from maptca.eval.cache import policy_digest

    top, seen = [], set()
    for i in sorted(range(len(scores)), key=lambda i: (-scores[i], i)):
        digest = policy_digest(policies[i])   # a chain that trained nothing new has its parent's weights
        if digest not in seen:
            seen.add(digest)
            top.append(i)
        if len(top) == dagger.val_top:
            break
    more = best_on_validation([policies[i] for i in top], spec, dagger.more_val_seeds, dagger.num_envs,
                              num_workers, cache_dir)[1]
    n, m = dagger.val_episodes, dagger.val_more_episodes
    pooled = {i: (n * scores[i] + m * s) / (n + m) for i, s in zip(top, more)}
    best = max(top, key=lambda i: (pooled[i], -i))
    log.info("DAgger re-validation (%d more scenes) of policies %s: %s; policy %d kept", m, top,
             " / ".join(f"{pooled[i]:.3f}" for i in top), best)
    return best, pooled


def validate_ensembles(policies: Sequence[TCAPolicy], pooled: dict[int, float], spec: PolicyEnvSpec,
                       dagger: DAggerConfig, cache_dir: Path | None = None, num_workers: int | None = None
                       ) -> list[tuple[list[int], TCAEnsemble, float]]:
    """For each of `dagger.val_ensemble_sizes` k, the ensemble of the k best re-validated candidates (`pooled`,
    from `revalidate_top`: index -> score) and its score on the same scenes (the validation's and the more ones): a
    list of (member indices, ensemble, score), the sizes that `pooled` has enough candidates for.

    Why: two candidates of one task err on different scenes, and their combined commands can damp what either
    does alone (lh4: 0.569 and 0.524 on 100 test scenes, the pair 0.620), though not for the best three of a
    whole stage, which each time a step their own way (docs/experiments.md, "Ensembles of candidates"). The
    candidates' own scores include the 25 scenes they were picked on, so an ensemble has to beat a score that
    runs high."""
    ranked = sorted(pooled, key=lambda i: (-pooled[i], i))
    seeds = list(dagger.val_seeds) + list(dagger.more_val_seeds)
    out = []
    for k in dagger.val_ensemble_sizes:
        if k > len(ranked):
            log.info("DAgger ensembles: %d re-validated candidates, too few for an ensemble of %d", len(ranked), k)
            continue
        members = ranked[:k]
        ensemble = TCAEnsemble([policies[i] for i in members], dagger.val_ensemble_combine)
        score = evaluate_policy(ensemble, spec, seeds, num_envs=dagger.num_envs, num_workers=num_workers,
                                progress=False, cache_dir=cache_dir).average_pa_success()
        log.info("DAgger ensemble of policies %s (%d scenes): %.3f, the best of them alone %.3f", members,
                 len(seeds), score, pooled[members[0]])
        out.append((members, ensemble, score))
    return out


def _round_corrections(policy: TCAPolicy, spec: PolicyEnvSpec, oracle: KeyposeOracle, dagger: DAggerConfig,
                       round_: int, cap: float | None, tag: str, work_dir: Path, key: str,
                       num_workers: int | None) -> Samples:
    """Round `round_`'s corrections under stall cap `cap` for the chain named `tag` (`chain_tag`): kept in
    `work_dir` for run `key` (read back on a resumed run), else collected on the round's seeds and written there
    atomically."""
    path = work_dir / f"corrections_round{round_}_{tag}.pt"
    kept = resume_state(path, key)
    if kept is not None:
        found = Samples(kept["va"], kept["progress"], kept["r_now"], kept["action"])
    else:
        found = collect_corrections(policy, spec, oracle, dagger.seeds(round_), dagger.num_envs, dagger.stride,
                                    cap, num_workers)
        save_atomic(training_state(key, va=found.va, progress=found.progress, r_now=found.r_now,
                                   action=found.action), path)
    log.info("DAgger round %d (%s): %d corrections from %d scenes", round_, tag, len(found),
             dagger.episodes)
    return found
