"""What both training stages of one LH task share: the task's inputs (`TaskData`), its demos, the checkpoint's
closed-loop check and the artifacts' names. The stages themselves are `maptca.train.bc_stage` (BC and
DAgger) and `maptca.train.dappo_stage` (DA-PPO), apart so that each training's code version counts its own
code only: a change to DA-PPO does not retrain BC."""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from maptca.eval.rollout import EvalResult, eval_seeds, evaluate_policy
from maptca.planner.lh_demo_io import LH_META
from maptca.planner.reward import to_pa_steps
from maptca.planner.schema import PlannerReply
from maptca.policy.features import free_push_rows
from maptca.policy.runtime import PolicyEnvSpec
from maptca.train.carry import fit_carry_strokes
from maptca.train.demos import align_pushes, body_names, load_lh_demo
from maptca.train.oracle import fit_strokes, relabel_pushes

POLICY_FILE, METRICS_FILE, CURVES_FILE = "policy.pt", "metrics.json", "curves.png"
# DA-PPO's fine-tuned policy where the validation kept BC's as the checkpoint: still there to evaluate or compare
FINETUNED_FILE = "finetuned_policy.pt"
STATE_FILE, MLFLOW_RUN_FILE = "training_state.pt", "mlflow_run_id"


@dataclass
class TaskData:
    """What both stages read for one partition."""

    partition: str
    task: str
    objects: tuple[str, ...]
    reply: PlannerReply
    lh_demo_root: Path
    horizon: int

    @property
    def fingerprint(self) -> str:
        """Identity of the inputs (plan and demos) for resuming: a changed input never resumes an old state."""
        meta = (self.lh_demo_root / LH_META).read_text()
        return json.dumps([self.partition, self.reply.model_dump_json(), meta, self.horizon])

    @functools.cached_property
    def pa_steps(self) -> list:
        """The plan's steps as the env's `PAStep`s (what the oracle and the push strokes are fitted on)."""
        return to_pa_steps(self.reply)

    @functools.cached_property
    def bodies(self) -> list[str]:
        """The VA's body names, in order (`body_names`: opens the LH_demo dataset, so read once)."""
        return body_names(self.lh_demo_root)

    def env_spec(self, max_plan_steps: int, push_hands: bool = False, hide_pushed: bool = False,
                 release_hands: Sequence[str] = ()) -> PolicyEnvSpec:
        return PolicyEnvSpec(self.task, self.objects, self.reply.model_dump_json(), self.horizon, max_plan_steps,
                             push_hands=push_hands, hide_pushed=hide_pushed, release_hands=release_hands)


def load_demos(data: TaskData, push_hands: bool, hide_pushed: bool = False, release_hands: Sequence[str] = ()
               ) -> tuple[list, dict]:
    """The partition's LH_demo episodes (`hide_pushed`: their VA frames hide what a free push moves, and its frames
    are labelled with one demo's path, `align_pushes`; `release_hands`: they hold the hands' closures while
    releasing into these containers) and, with `push_hands`, the stroke of each push (by plan step: a free push's
    `PushStroke`, a carried object's `CarryStroke`), fitted on the demos, whose push frames are then relabelled
    with it (`relabel_pushes`). Both stages read the demos through this, so DA-PPO's demonstration loss sees the
    labels BC learnt."""
    episodes = load_lh_demo(data.lh_demo_root, data.task, data.horizon, data.pa_steps, push_hands=push_hands,
                            hide_pushed=hide_pushed, release_hands=release_hands)
    if hide_pushed:   # the push is then timed by the clock alone: one path to follow (`align_pushes`)
        episodes = align_pushes(episodes, data.pa_steps, free_push_rows(data.pa_steps))
    if not push_hands:
        return episodes, {}
    strokes = {**fit_strokes(episodes, data.pa_steps, data.bodies),
               **fit_carry_strokes(episodes, data.pa_steps, data.bodies)}
    return relabel_pushes(episodes, data.pa_steps, strokes), strokes


def demo_horizon(lh_demo_root: str | Path, factor: float) -> int:
    """Episode horizon: `factor` times the longest LH demo."""
    if factor < 1.0:
        raise ValueError(f"horizon_factor must be >= 1; got {factor}")
    demos = json.loads((Path(lh_demo_root) / LH_META).read_text())["demos"]
    return int(math.ceil(factor * max(d["frames"] for d in demos if d["success"])))


@dataclass(frozen=True)
class CheckpointEval:
    """The closed-loop check of a trained checkpoint: `episodes` episodes on seeds from `seed0`, `num_envs` envs
    on `num_workers` processes (None: the vector env's default), results kept in `cache_dir` (None: not kept;
    see `maptca.eval.cache`)."""

    episodes: int
    seed0: int
    num_envs: int = 8
    num_workers: int | None = None
    cache_dir: Path | None = None

    def run(self, policy, spec) -> EvalResult:
        return evaluate_policy(policy, spec, eval_seeds(self.episodes, self.seed0), num_envs=self.num_envs,
                               num_workers=self.num_workers, cache_dir=self.cache_dir)


def eval_summary(result: EvalResult) -> dict:
    """A checkpoint's check as the stages' summaries and metrics files hold it."""
    return {"episodes": result.episodes, "seeds": result.seeds, "pa_success": result.pa_success(),
            "average_pa_success": result.average_pa_success(), "task_success": result.task_success(),
            "mean_return": float(np.mean(result.returns)), "mean_length": float(np.mean(result.lengths)),
            "sim_unstable_episodes": result.unstable_episodes()}


def mlflow_run_id(work: Path, key: str) -> str | None:
    """The MLflow run a stage's training `key` logs to, if `work` records one (a resumed run goes on in it)."""
    f = work / MLFLOW_RUN_FILE
    if f.exists():
        saved_key, _, run_id = f.read_text().partition(" ")
        return run_id.strip() if saved_key == key else None
    return None

