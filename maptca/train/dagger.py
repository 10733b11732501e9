"""DAgger with a keypose oracle: the BC policy drives new scenes, and the frames where an arm lifts, moves, tilts
or releases are labelled with the pose the demos rest at for that step, taken relative to the body the step is
about; the frames of a grasp or a push with the demos' mean trajectory of the step at the same time into it. BC
is then retrained from fresh weights on the demos plus these corrections.

The oracle and why it labels as it does are `maptca.train.oracle`'s; the choice among the trained policies is
`maptca.train.selection`'s.

An arm stalled on a step (its phase clock past a stall cap times the demos' longest run of that step) is not
labelled: a stalled move yields a near-copy every kept frame until the horizon. On lh2 seed 1 that flood
was 70 % of the corrections and the retrained policy lost both grasps (average PA success 0.30 against BC's 0.54;
with the cap 1.5, 0.62). The cap is not better everywhere: on lh3 seed 0 it keeps the cup's stalled move and tilt
untaught (validation 0.52 with the cap, 0.702 without). So each cap of `DAggerConfig.stall_factors` (None: no
cap) is a chain of its own: its rounds collect and train on their own corrections, and the validation
(`maptca.train.selection`) picks among every chain's rounds and BC."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from maptca.eval.rollout import env_actions
from maptca.policy.action import PER_ARM
from maptca.policy.ensemble import BLEND_RULES
from maptca.policy.features import WindowBuffer, active_row, release_containers
from maptca.policy.runtime import PolicyEnvSpec
from maptca.policy.tca import TCAPolicy
from maptca.sim.robot import ARMS
from maptca.sim.vector import VectorEnv
from maptca.train.bc import BCConfig, BCResult, train_bc
from maptca.train.checkpoint import resume_state, save_atomic, training_state
from maptca.train.demos import Samples
from maptca.train.oracle import ORACLE_KINDS, KeyposeOracle

log = logging.getLogger(__name__)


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
    # and, on a plan with a free push, a BC policy that sees its pushing hand (`TCAConfig.push_hands`, at the
    # stage's seed) drives each free push of the best candidate (a `TCAEnsemble` routed by plan step) on the same
    # scenes, the checkpoint if it scores above the rest (`maptca.train.push_expert`)
    val_push_expert: bool = False
    # the containers (`MOVABLE_CONTAINERS`) whose releases the oracles leave to the demos: they label none of their
    # frames, which come from the demos alone (`gentle_release_rows`, `KeyposeOracle.fit`'s `leave`). Into lh4's
    # tray the oracle's release blocked the policy's, into lh2's drawer it is what the releases need (README)
    demo_releases: tuple[str, ...] = ()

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
        if self.val_push_expert and not self.val_top:
            raise ValueError("DAggerConfig.val_push_expert needs val_top (the push expert is scored on the "
                             f"re-validation's scenes, against its best candidate); got val_top {self.val_top!r}")
        if not isinstance(self.val_ensemble_sizes, (list, tuple)):
            raise ValueError("DAggerConfig.val_ensemble_sizes must be a list or tuple; got "
                             f"{self.val_ensemble_sizes!r}")
        self.val_ensemble_sizes = tuple(self.val_ensemble_sizes)
        bad = [k for k in self.val_ensemble_sizes if not (isinstance(k, int) and 2 <= k <= self.val_top)]
        if bad or len(set(self.val_ensemble_sizes)) < len(self.val_ensemble_sizes):
            raise ValueError(f"DAggerConfig.val_ensemble_sizes must be distinct member counts from 2 to val_top "
                             f"({self.val_top!r}: the ensembles are of the re-validated candidates); got "
                             f"{list(self.val_ensemble_sizes)!r}")
        if self.val_ensemble_combine not in BLEND_RULES:
            raise ValueError(f"DAggerConfig.val_ensemble_combine must be one of {BLEND_RULES}; got "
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
        self.demo_releases = release_containers("DAggerConfig.demo_releases", self.demo_releases)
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
                  if k not in ("rounds", "stall_factors", "oracles", "demo_releases")}
        return {**fields, "stall_factor": cap}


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
