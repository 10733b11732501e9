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
the step began, in 2 of 6 (the policy had moved it before).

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
(`DAggerConfig.label_grasps` (False, True)), and the validation chooses; it ranked the two oracles as the
test did on all four tasks.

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

import logging
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from maptca.eval.rollout import best_on_validation
from maptca.policy.action import PER_ARM
from maptca.policy.features import CLOCK_SCALE, WindowBuffer, active_row, arm_rows
from maptca.policy.runtime import PolicyEnvSpec
from maptca.policy.tca import TCAPolicy
from maptca.sim.robot import ARMS
from maptca.sim.vector import VectorEnv
from maptca.train.bc import BCConfig, BCResult, train_bc
from maptca.train.checkpoint import resume_state, save_atomic
from maptca.train.demos import DemoEpisode, Samples

log = logging.getLogger(__name__)

ORACLE_PAS = ("lift", "move", "tilt", "release", "push")   # grasps too in a chain of `DAggerConfig.label_grasps`
TRAJECTORY_PAS = ("grasp", "push")   # labelled with the demos' mean trajectory, the others with one pose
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
    # the oracles, one chain per cap each: False labels no grasp, True the grasps too (`KeyposeOracle.fit`)
    label_grasps: tuple[bool, ...] = (False,)
    val_episodes: int = 25    # validation scenes each round's policy runs to pick the best (0: keep the last)
    val_seed0: int = 30_000   # their seeds: val_seed0, ... (apart from the rounds' and the evaluation's)

    def __post_init__(self):
        if self.rounds < 0:
            raise ValueError(f"DAggerConfig.rounds must be >= 0; got {self.rounds!r}")
        if self.val_episodes < 0:
            raise ValueError(f"DAggerConfig.val_episodes must be >= 0; got {self.val_episodes!r}")
        for name in ("episodes", "num_envs", "stride", "demo_repeat"):
            if getattr(self, name) < 1:
                raise ValueError(f"DAggerConfig.{name} must be >= 1; got {getattr(self, name)!r}")
        for name in ("stall_factors", "label_grasps"):   # (a bare value would be a TypeError deep in tuple())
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
        self.label_grasps = tuple(self.label_grasps)
        if not self.label_grasps or any(not isinstance(g, bool) for g in self.label_grasps) \
                or len(set(self.label_grasps)) < len(self.label_grasps):
            raise ValueError("DAggerConfig.label_grasps must be False, True or both, each once; "
                             f"got {self.label_grasps!r}")

    @property
    def chains(self) -> list[tuple[float | None, bool]]:
        """Every chain's (stall cap, grasps labelled), in the validation's tie order: the oracles in
        `label_grasps`' order, each with the caps in `stall_factors`' order."""
        return [(cap, grasps) for grasps in self.label_grasps for cap in self.stall_factors]

    def seeds(self, round_: int) -> list[int]:
        """The scenes of DAgger round `round_` (1, 2, ...)."""
        start = self.seed0 + 1000 * (round_ - 1)
        return list(range(start, start + self.episodes))

    def training_fields(self) -> dict:
        """The fields the trainings depend on (a run key's part): the validation only picks among them."""
        return {k: v for k, v in asdict(self).items() if not k.startswith("val_")}

    def chain_fields(self, cap: float | None) -> dict:
        """The fields one chain's corrections and trainings depend on (its run keys' part): the training fields
        with its cap as `stall_factor`, less `rounds`: round r depends on rounds 1..r only, so adding a round
        trains only the new one."""
        # (what the oracle labels, `label_grasps` among it, is in the round keys through `KeyposeOracle.identity`)
        fields = {k: v for k, v in self.training_fields().items()
                  if k not in ("rounds", "stall_factors", "label_grasps")}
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


def _body_xyz(va: np.ndarray, body: int) -> np.ndarray:
    """The position of VA body `body` in a VA frame (F,) (`maptca.policy.features.VAFeatures`: 7 per body first)."""
    return va[..., 7 * body:7 * body + 3]


def _clock(va: np.ndarray, n_bodies: int, arm: int) -> np.ndarray:
    """Arm `arm`'s phase clock in VA frames (..., F): after the bodies' poses and the time."""
    return va[..., 7 * n_bodies + 1 + arm]


class KeyposeOracle:
    """Per plan step of a lift, move, tilt or release, the pose the demos rest at, relative to the step's body;
    per push, the demos' mean trajectory."""

    def __init__(self, labels: dict[int, StepLabel], steps: Sequence, n_bodies: int):
        self.labels = labels
        self.rows = arm_rows([s.arm for s in steps])
        self.n_bodies = n_bodies

    @classmethod
    def fit(cls, episodes: Sequence[DemoEpisode], steps: Sequence, bodies: Sequence[str],
            label_grasps: bool = False) -> "KeyposeOracle":
        """From demo episodes whose actions are the relabelled goals (`maptca.train.demos.relabel_goals`): the
        label of a step's first frame is where the arm comes to rest, as an offset from the lifted object where
        the lift began, or from the move's, tilt's or release's target body (absolute when the target is not
        observed). A grasp's or a push's label is the mean over the demos of the arm's action (pose and closure)
        at each frame of the step, a demo shorter than the longest holding its last, a grasp's position relative
        to the object where the step began and a push's in the world; its `offset` and `rotation` are the end's.

        Args:
            steps: the plan steps (`maptca.sim.plans.PAStep`: arm, pa, body, target).
            bodies: the VA's body names, in order.
            label_grasps: label the grasps too (see the module's docstring: it helps on some tasks only).
        """
        rows = arm_rows([s.arm for s in steps])
        index = {b: i for i, b in enumerate(bodies)}
        labels = {}
        labelled = (*ORACLE_PAS, "grasp") if label_grasps else ORACLE_PAS
        for i, s in enumerate(steps):
            if s.pa not in labelled:
                continue
            k = ARMS.index(s.arm)
            if s.pa == "push":   # driven to where the reward's region is, fixed in the scene
                ref = None
            else:                # a grasp and a lift are about the object, the others about their target
                ref = index.get(s.body) if s.pa in ("grasp", "lift") else index.get(s.target)
            offsets, rotations, opened, runs, longest = [], [], [], [], 0.0
            for e in episodes:
                active = np.flatnonzero([active_row(p, rows[s.arm]) == i for p in e.progress])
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
            if not offsets:
                raise ValueError(f"KeyposeOracle: plan step {i} ({s.arm} {s.pa} {s.body}) is active in no demo")
            if s.pa == "release" and not opened:
                raise ValueError(f"KeyposeOracle: plan step {i} ({s.arm} release {s.body}) opens the hand in no demo")
            if s.pa in TRAJECTORY_PAS:
                n = max(len(r) for r in runs)
                padded = np.stack([np.concatenate([r, np.repeat(r[-1:], n - len(r), 0)]) for r in runs])
                trajectory = padded.mean(0)
                labels[i] = StepLabel(k, s.pa, ref, trajectory[-1, :3], trajectory[-1, 3:PER_ARM - 1],
                                      padded[:, :, :3].std(0).max(0), longest, trajectory=trajectory)
                continue
            labels[i] = StepLabel(k, s.pa, ref, np.mean(offsets, 0), np.mean(rotations, 0), np.std(offsets, 0),
                                  longest, index[s.body] if s.pa == "release" else None,
                                  float(np.mean(opened)) if opened else 0.0)
        return cls(labels, steps, len(bodies))

    @property
    def identity(self) -> str:
        """What the oracle labels, for the run keys of the corrections and the trainings on them: its plan
        steps and how each is labelled (the labels' values follow from the demos, which the keys hold)."""
        return ",".join(f"{i}:{lab.pa}{'~trajectory' if lab.trajectory is not None else ''}"
                        for i, lab in sorted(self.labels.items()))

    @property
    def labels_grasps(self) -> bool:
        return any(lab.pa == "grasp" for lab in self.labels.values())

    def label(self, va: np.ndarray, progress: np.ndarray, anchors: dict[int, np.ndarray],
              stall_factor: float | None = None) -> np.ndarray | None:
        """The action label (A,) of one frame (va (F,), the latest VA frame; progress (S, 3)), NaN where the oracle
        has nothing to say; None when no arm is on a step it labels.

        `anchors`: per step, the reference body's position when the step began (`anchor`); a lift's object
        moves with the hand, so its label stays where the lift started. An arm that has been on its step longer
        than `stall_factor` times the demos' longest run of it is not labelled (stalled; None: no cap)."""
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
                mean, _ = policy(torch.tensor(va, device=device), torch.tensor(obs["progress"], device=device),
                                 torch.tensor(obs["r_now"][:, 0], device=device))
                action = policy.env_action(mean).cpu().numpy().astype(np.float64)
                for j in np.flatnonzero(~finished):
                    frame, prog = va[j, -1], obs["progress"][j]
                    for arm, rows in oracle.rows.items():
                        i = active_row(prog, rows)
                        if i != current[j].get(arm):
                            current[j][arm] = i
                            if (a := oracle.anchor(i, frame)) is not None:
                                anchors[j][i] = a
                    label = oracle.label(frame, prog, anchors[j], stall_factor)
                    if label is not None and t % stride == 0:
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
    label_grasps: bool = False

    @property
    def name(self) -> str:
        return "bc" if self.round == 0 else f"round{self.round}/{chain_tag(self.stall_factor, self.label_grasps)}"


def chain_tag(cap: float | None, grasps: bool) -> str:
    """A chain's name in its files and its candidates' names: the cap exactly (repr), so no two caps share one,
    and "-grasps" where its oracle labels grasps."""
    return ("stall-none" if cap is None else f"stall{cap!r}") + ("-grasps" if grasps else "")


def train_with_corrections(build: Callable[[], TCAPolicy], demos: Samples, val: Samples, bc: BCConfig,
                           dagger: DAggerConfig, spec: PolicyEnvSpec, oracles: dict[bool, KeyposeOracle],
                           work_dir: Path, key: str, chain_keys: dict[float | None, str], metrics=None,
                           on_epoch_end=None, num_workers: int | None = None
                           ) -> tuple[list[TCAPolicy], list[Candidate], BCResult]:
    """BC on the demos, then per chain (`dagger.chains`: a stall cap and an oracle, `oracles[label_grasps]`)
    `dagger.rounds` rounds of: the chain's last policy (BC's first) drives new scenes, the oracle labels them
    under the cap, and a fresh policy (`build()`, the same initial weights) is trained on the demos
    (`demo_repeat` times) plus every round's corrections of the chain so far.

    `key` identifies BC's training, which no DAgger field changes; `chain_keys[cap]` a chain's (its inputs with
    `dagger.chain_fields(cap)`), to which the round and the oracle's identity are added. Every training
    resumes from its own state file in `work_dir`, and each round's corrections are kept there, so an interrupted
    run resumes where it stopped. Returns every policy (BC's first, then each chain's rounds in order), what each
    is (`Candidate`), and the history (every training's epochs in one list, numbered on; a row's `dagger_round`,
    `dagger_stall` and `dagger_grasps` say which training it belongs to)."""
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
                        "dagger_stall": candidate.stall_factor, "dagger_grasps": candidate.label_grasps,
                        "train_samples": len(train_set)}
                       for row in result.history)
        return policy

    bc_policy = train(demos, "training_state_round0.pt", f"{key}/round0", Candidate(0))
    policies, candidates = [bc_policy], [Candidate(0)]
    for cap, grasps in dagger.chains:
        oracle = oracles[grasps]
        if oracle.labels_grasps != grasps:
            raise ValueError(f"train_with_corrections: oracles[{grasps}] labels grasps: {oracle.labels_grasps}")
        # the files of a grasp-labelled chain are its own: dropping that chain leaves the others' as they were
        tag = chain_tag(cap, grasps)
        driver, corrections = bc_policy, []
        for r in range(1, dagger.rounds + 1):
            # a round's corrections, and so its training, depend on what the oracle labels; BC's does not
            round_key = f"{chain_keys[cap]}/round{r}/{oracle.identity}"
            corrections.append(_round_corrections(driver, spec, oracle, dagger, r, cap, tag, work_dir, round_key,
                                                  num_workers))
            candidate = Candidate(r, cap, sum(len(c) for c in corrections), grasps)
            driver = train(concat([demos] * dagger.demo_repeat + corrections), f"training_state_round{r}_{tag}.pt",
                           round_key, candidate)
            policies.append(driver)
            candidates.append(candidate)
    return policies, candidates, BCResult(history, resumed)


def select_round(policies: Sequence[TCAPolicy], spec: PolicyEnvSpec, dagger: DAggerConfig,
                 cache_dir: Path | None = None, num_workers: int | None = None) -> tuple[int, list[float]]:
    """The index of the policy (of `train_with_corrections`'s) with the highest average PA success on the
    validation scenes, the earliest of a tie (BC, then the chains in `DAggerConfig.chains`' order: the oracle
    without grasp labels first, and the capped chains, with fewer corrections), and every policy's score; the
    last policy, and no scores, with `val_episodes` 0."""
    if not dagger.val_episodes or len(policies) == 1:
        return len(policies) - 1, []
    seeds = list(range(dagger.val_seed0, dagger.val_seed0 + dagger.val_episodes))
    best, scores = best_on_validation(policies, spec, seeds, dagger.num_envs, num_workers, cache_dir)
    log.info("DAgger validation (%d scenes): average PA success %s; policy %d kept", len(seeds),
             " / ".join(f"{s:.3f}" for s in scores), best)
    return best, scores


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
        save_atomic({"run_key": key, "va": found.va, "progress": found.progress, "r_now": found.r_now,
                     "action": found.action}, path)
    log.info("DAgger round %d (%s): %d corrections from %d scenes", round_, tag, len(found),
             dagger.episodes)
    return found
