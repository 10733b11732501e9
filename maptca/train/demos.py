"""LH_demo as training data: per-episode feature arrays, BC samples, and the policy's fixed context (plan and
demo tokens, VA normalisation) built from them."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from itertools import groupby
from pathlib import Path

import numpy as np
import torch

from maptca.data.dpa import load_lerobot, read_columns
from maptca.data.features import ACTION_TASK_SPACE, OBS_ENV_STATE, OBS_STATE
from maptca.planner.lh_demo_io import LH_META, PLAN_PROGRESS, REWARD_NOW, TARGET_POSE
from maptca.policy.action import PER_ARM, pose_action
from maptca.policy.features import (VAFeatures, active_row, arm_rows, demo_tokens, pad_progress, push_rows,
                                    gentle_release_rows, pushed_bodies, unoriented_bodies, windows)
from maptca.policy.tca import VA_STD_FLOOR
from maptca.sim.robot import ARMS
from maptca.sim.tasks import TASKS


@dataclass
class DemoEpisode:
    va: np.ndarray         # (T, F) VA frames
    progress: np.ndarray   # (T, S, 3) R_LLM(o_t) per plan step
    r_now: np.ndarray      # (T,) R_LLM(o_t)
    action: np.ndarray     # (T, 20) the policy's actions: target poses and closures (maptca.policy.action)
    noise_mask: np.ndarray | None = None   # (F,) VAFeatures.physical_mask of these frames
    hands: np.ndarray | None = None        # (T, 2, 3) each hand's grasp-site position (what pushes are labelled from)


@dataclass
class Samples:
    """Windowed (observation, action) pairs as tensors: va (N, W, F), progress (N, S, 3), r_now (N,), action (N, A)."""

    va: torch.Tensor
    progress: torch.Tensor
    r_now: torch.Tensor
    action: torch.Tensor

    def __len__(self) -> int:
        return len(self.action)

    def take(self, idx) -> "Samples":
        return Samples(self.va[idx], self.progress[idx], self.r_now[idx], self.action[idx])

    def to(self, device) -> "Samples":
        return Samples(*(t.to(device) for t in (self.va, self.progress, self.r_now, self.action)))


# Plan steps whose demo frames are labelled with the target pose where the arm's target comes to rest after the
# step, not the layer's target of that frame: a lift or a move is a place to reach, and its path through free
# space does not matter. The frame's own target sits about a centimetre ahead of the hand, so a cloned policy
# that is slightly off learns "target = about here" and stops short (of the bowl: the move then fails). Nor is
# the step's last frame the place: the step latches the moment its predicate holds (a lift at the height
# threshold, a move at the edge of the region), while the demonstrator's hand went on 3-4 cm before it stopped,
# and a policy aiming at the threshold ends on either side of it. A tilt is a pose to reach as well: labelled with
# the next small turn of each frame, the cloned hand stopped turning part-way and poured in 2 of 25 lh3 episodes,
# in 6 with the tilt's end pose as the label (the label covers the orientation too). A grasp keeps its path (the
# approach from above; releases: PAUSE_PAS). Measured on the default preset's BC (README).
GOAL_PAS = ("lift", "move", "tilt")


# Plan steps whose frames are labelled with keyframes of the demo's target (as in keyframe-based imitation): a
# release pauses above the container, lowers the object, pauses while the hand opens, and rises. Every frame up to
# the lowest pause aims at it, the frames after it at the next pause (`_release_keyframes`). With the frame's own
# target (a centimetre ahead of the hand) the cloned policy lowered about 2 cm too little, opened half-way and
# dragged the object out of the bowl; with the next pause, the first frames (the pause above the container) taught
# "stay here", and in closed loop the hand waited there for the demos' time of day to lower, drifting off (README).
PAUSE_PAS = ("release",)
PAUSE_TOL = 5e-4   # m per frame: a target that moves less than this is pausing


def _pauses(pos: np.ndarray) -> np.ndarray:
    """The frames of target positions (n, 3) where the target pauses (moves less than PAUSE_TOL to the next
    frame), in order; the last frame always counts as one."""
    return np.flatnonzero(np.append(np.linalg.norm(np.diff(pos, axis=0), axis=1) < PAUSE_TOL, True))


def _next_pause(pos: np.ndarray, pauses: np.ndarray | None = None) -> np.ndarray:
    """For each frame of target positions (n, 3), the index of the first frame at or after it where the target
    pauses (`_pauses`, or the given `pauses` of `pos`); the last frame if it never does."""
    pauses = _pauses(pos) if pauses is None else pauses
    return pauses[np.searchsorted(pauses, np.arange(len(pos)))]


def _release_keyframes(pos: np.ndarray) -> np.ndarray:
    """For each frame of a release's target positions (n, 3), the frame it aims at: the lowest pause (where the
    hand opens) for every frame up to it, then the next pause (`_next_pause`)."""
    pauses = _pauses(pos)
    idx = _next_pause(pos, pauses)
    bottom = pauses[np.argmin(pos[pauses, 2])]
    idx[:bottom] = bottom
    return idx


def relabel_goals(action: np.ndarray, progress: np.ndarray, steps: Sequence, goal_pas: Sequence[str] = GOAL_PAS,
                  pause_pas: Sequence[str] = PAUSE_PAS) -> np.ndarray:
    """One episode's actions (T, 20) with, per arm, the target pose (not the closure) relabelled on the frames of
    its active steps: on a `goal_pas` step, every frame aims at the target where the arm's target first comes to
    rest at or after the step's last frame (`_next_pause` over the episode); on a
    `pause_pas` step, at the lowest pause of the target, then its next pause (`_release_keyframes`). `progress`
    (T, S, 3) says which step is active (`active_row`); `steps`: the plan steps (`.arm`, `.pa`)."""
    out = action.copy()
    rows = arm_rows([s.arm for s in steps])
    for k, arm in enumerate(ARMS):
        pose = slice(k * PER_ARM, k * PER_ARM + PER_ARM - 1)
        pos = action[:, pose.start:pose.start + 3]   # the arm's target positions
        rest = _next_pause(pos)                      # where the arm's target next comes to rest
        start = 0
        for row, run in groupby(active_row(p, rows[arm]) for p in progress):   # runs of one active step
            end = start + len(list(run))
            pa = steps[row].pa if row is not None else None
            if pa in goal_pas:
                out[start:end, pose] = action[rest[end - 1], pose]
            elif pa in pause_pas:
                out[start:end, pose] = action[start + _release_keyframes(pos[start:end]), pose]
            start = end
    return out


def step_frames(episode: DemoEpisode, arm_rows_: Sequence[int], step: int) -> np.ndarray:
    """The frames of a demo episode on which plan row `step` is its arm's active step (`arm_rows_`: the arm's
    rows)."""
    return np.flatnonzero([active_row(p, arm_rows_) == step for p in episode.progress])


def align_pushes(episodes: Sequence[DemoEpisode], steps: Sequence, rows: Sequence[int]) -> list[DemoEpisode]:
    """The episodes with the frames of each push in `rows` (plan rows; `steps`: the plan's steps) labelled with one
    demo's path of that push, at the same time into the step (its last frame held past its end): the medoid's, the
    demo whose path (pose and closure) lies nearest the others'. Why: a policy that does not see what it pushes
    (`hide_pushed`) can time the push only by its clock, and the demos reach the turn of their path 10-20 steps
    apart, so the clone of their mixture regresses to the mean path and cuts its corner: on lh2 its fist withdrew
    to 11 cm where the demos' went to 0, came down inside the open drawer, and wedged it 5 cm short of closed."""
    out = [replace(e, action=e.action.copy()) for e in episodes]
    arm_of = arm_rows([s.arm for s in steps])
    for i in rows:
        k = ARMS.index(steps[i].arm)
        cols = slice(k * PER_ARM, (k + 1) * PER_ARM)
        frames = [step_frames(e, arm_of[steps[i].arm], i) for e in episodes]
        if any(len(f) == 0 for f in frames):
            raise ValueError(f"align_pushes: plan step {i} ({steps[i].key}) is not active in every demo")
        L = max(len(f) for f in frames)
        paths = np.stack([e.action[np.concatenate([f, np.repeat(f[-1:], L - len(f))]), cols]
                          for e, f in zip(episodes, frames)])   # (N, L, PER_ARM)
        spread = np.linalg.norm(paths[:, None] - paths[None], axis=-1).mean(axis=-1).sum(axis=1)
        ref = paths[int(np.argmin(spread))]
        for e, f in zip(out, frames):
            e.action[f, cols] = ref[np.minimum(np.arange(len(f)), L - 1)]
    return out


def body_names(dataset) -> list[str]:
    """The observed bodies of an LH_demo dataset (a `LeRobotDataset` or its root), in VA order."""
    if isinstance(dataset, (str, Path)):
        dataset = load_lerobot(dataset)
    return [n.split(".")[0] for n in dataset.meta.features[OBS_ENV_STATE]["names"][::7]]   # "obj_a.x", ...


def load_lh_demo(root: str | Path, task: str, horizon: int, steps: Sequence, robot_state: bool = False,
                 goal_pas: Sequence[str] = GOAL_PAS, pause_pas: Sequence[str] = PAUSE_PAS,
                 push_hands: bool = False, hide_pushed: bool = False, release_hands: Sequence[str] = ()
                 ) -> list[DemoEpisode]:
    """Every episode of the LH_demo dataset at `root`, featurised for the policy (VA time scale `horizon`;
    `steps`: the plan's steps as the env's `PAStep`s, `to_pa_steps`; actions relabelled by `relabel_goals` with
    `goal_pas` and `pause_pas`; `push_hands`: the VA frames hold the hands while pushing, `hide_pushed`: they hide
    what a free push moves, `release_hands`: they hold the hands' closures while releasing into these containers,
    `VAFeatures`)."""
    dataset = load_lerobot(root)
    data = read_columns(dataset, "episode_index", OBS_STATE, OBS_ENV_STATE, PLAN_PROGRESS, REWARD_NOW,
                        ACTION_TASK_SPACE, TARGET_POSE)
    ep = data["episode_index"].reshape(-1)
    state, env_state = data[OBS_STATE], data[OBS_ENV_STATE]
    progress, r_now = data[PLAN_PROGRESS], data[REWARD_NOW].reshape(-1)
    command, target = data[ACTION_TASK_SPACE], data[TARGET_POSE].reshape(-1, 2, 7)
    action = pose_action(target, command[:, [6, 13]])
    bodies = body_names(dataset)
    objects = TASKS[task].scene_objects(json.loads((Path(root) / LH_META).read_text()).get("objects") or ())
    va = VAFeatures(task, len(bodies), horizon, robot_state, unoriented_bodies(bodies, objects),
                    push_rows(steps) if push_hands else None, pushed_bodies(steps, bodies) if hide_pushed else None,
                    gentle_release_rows(steps, release_hands) if release_hands else None)
    step_arms = [s.arm for s in steps]
    out = []
    for e in np.unique(ep):
        rows = np.flatnonzero(ep == e)
        prog = progress[rows].reshape(len(rows), -1, 3)
        out.append(DemoEpisode(va=va.frames(state[rows], env_state[rows], prog, step_arms),
                               progress=prog, r_now=r_now[rows],
                               action=relabel_goals(action[rows], prog, steps, goal_pas, pause_pas),
                               noise_mask=va.physical_mask(), hands=va.hand_positions(state[rows])))
    if not out:
        raise ValueError(f"LH_demo dataset at {root} has no episodes")
    return out


def to_samples(episodes: list[DemoEpisode], window: int, max_plan_steps: int) -> Samples:
    va = np.concatenate([windows(e.va, window) for e in episodes])
    progress = np.concatenate([pad_progress(e.progress, max_plan_steps) for e in episodes])
    r_now = np.concatenate([e.r_now for e in episodes]).astype(np.float32)
    action = np.concatenate([e.action for e in episodes])
    return Samples(*(torch.from_numpy(np.ascontiguousarray(x)) for x in (va, progress, r_now, action)))


def split_episodes(episodes: list[DemoEpisode], val_fraction: float, seed: int
                   ) -> tuple[list[DemoEpisode], list[DemoEpisode]]:
    """Held-out split by whole episodes (at least one each side when there are two or more)."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1); got {val_fraction}")
    n = len(episodes)
    n_val = 0 if n < 2 or val_fraction == 0 else min(n - 1, max(1, round(val_fraction * n)))
    order = np.random.default_rng(seed).permutation(n)
    val = set(order[:n_val].tolist())
    return [e for i, e in enumerate(episodes) if i not in val], [e for i, e in enumerate(episodes) if i in val]


@dataclass
class PolicyContext:
    """The fixed inputs of a TCA policy for one LH task (become module buffers)."""

    va_mean: np.ndarray       # (F,)
    va_std: np.ndarray        # (F,)
    plan_static: np.ndarray   # (S, P)
    demo_static: np.ndarray   # (K, D)
    demo_reward: np.ndarray   # (K,)
    action_mean: np.ndarray   # (A,)
    action_std: np.ndarray    # (A,)


def build_context(episodes: list[DemoEpisode], plan_static: np.ndarray, demo_keyframes: int) -> PolicyContext:
    """VA and action statistics over all frames (a hidden pose's over the frames that show it, `VAFeatures`); demo
    tokens from the first episode (the reference demo), a hidden pose there at its mean."""
    frames = np.concatenate([e.va for e in episodes])
    seen = np.isfinite(frames).any(axis=0)
    if not seen.all():
        raise ValueError(f"build_context: VA features {np.flatnonzero(~seen).tolist()} are hidden in every frame")
    mean, std = np.nanmean(frames, axis=0), np.nanstd(frames, axis=0)
    ref = episodes[0]
    va_norm = np.nan_to_num((ref.va - mean) / np.maximum(std, VA_STD_FLOOR), nan=0.0)
    static, reward = demo_tokens(va_norm, ref.r_now, ref.progress, demo_keyframes)
    actions = np.concatenate([e.action for e in episodes])
    return PolicyContext(mean.astype(np.float32), std.astype(np.float32), plan_static, static, reward,
                         actions.mean(axis=0).astype(np.float32), actions.std(axis=0).astype(np.float32))
