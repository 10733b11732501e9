"""LH_demo on disk: a LeRobot v3.0 dataset of synthesised whole-task demonstrations, one per scene variant."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from maptca.data.dpa import new_lerobot_dataset
from maptca.data.features import (ACTION, ACTION_TASK_SPACE, DONE, OBS_ENV_STATE, OBS_STATE, POSE_NAMES, REWARD,
                                  dpa_features)
from maptca.planner.demo import LHDemo

REWARD_DIST = "next.reward_dist"
PLAN_STEP = "plan.step"   # per arm: index of the plan step it performs (-1: none)
PLAN_PROGRESS = "observation.plan_progress"   # (S * 3,) RewardLLM.progress at s_t, flattened
REWARD_NOW = "observation.reward_llm"         # (1,) R_LLM(o_t) at s_t
TARGET_POSE = "action.target_pose"            # (14,) per arm the task-space target after the step: x y z qw qx qy qz
LH_META = "meta/lh_demo.json"


def lh_demo_features(bodies: Sequence[str], plan_steps: int) -> dict[str, dict]:
    f = dpa_features()
    f[OBS_ENV_STATE] = {"dtype": "float32", "shape": (7 * len(bodies),),
                        "names": [f"{b}.{n}" for b in bodies for n in POSE_NAMES]}
    f[REWARD_DIST] = {"dtype": "float32", "shape": (1,), "names": None}
    f[PLAN_STEP] = {"dtype": "int64", "shape": (2,), "names": ["left", "right"]}
    f[PLAN_PROGRESS] = {"dtype": "float32", "shape": (3 * plan_steps,),
                        "names": [f"step{i}.{n}" for i in range(plan_steps) for n in ("done", "active", "shaped")]}
    f[REWARD_NOW] = {"dtype": "float32", "shape": (1,), "names": None}
    f[TARGET_POSE] = {"dtype": "float32", "shape": (14,),
                      "names": [f"{arm}.{n}" for arm in ("left", "right") for n in ("x", "y", "z", "qw", "qx", "qy", "qz")]}
    return f


def write_lh_demos(demos: Sequence[LHDemo], root: str | Path, repo_id: str, fps: int, request: str,
                   bodies: Sequence[str], meta: dict) -> Path:
    """Writes the successful `demos` as one LeRobot dataset at `root` (atomically); `meta` goes to
    ``meta/lh_demo.json`` with the per-demo outcomes."""
    good = [d for d in demos if d.success]
    if not good:
        raise ValueError(f"no successful LH demo among {len(demos)} to write to {root}")
    root = Path(root).resolve()
    plan_steps = good[0].progress.shape[1]
    with new_lerobot_dataset(root, repo_id, fps, lh_demo_features(bodies, plan_steps)) as (ds, out):
        try:
            for d in good:
                last = len(d.reward) - 1
                for t in range(len(d.reward)):
                    ds.add_frame({OBS_STATE: d.state[t].astype(np.float32),
                                  OBS_ENV_STATE: d.environment_state[t].astype(np.float32),
                                  ACTION: d.action[t].astype(np.float32),
                                  ACTION_TASK_SPACE: d.command[t].astype(np.float32),
                                  REWARD: np.array([d.reward[t]], np.float32),
                                  REWARD_DIST: np.array([d.r_dist[t]], np.float32),
                                  DONE: np.array([t == last]), PLAN_STEP: d.step_index[t].astype(np.int64),
                                  PLAN_PROGRESS: d.progress[t].reshape(-1).astype(np.float32),
                                  REWARD_NOW: np.array([d.reward_now[t]], np.float32),
                                  TARGET_POSE: d.target_pose[t].reshape(-1).astype(np.float32),
                                  "task": request})
                ds.save_episode()
        finally:
            ds.finalize()
        outcomes = [{"seed": d.seed, "success": d.success, "frames": len(d.reward), "pa_results": d.pa_results,
                     "dpa_episodes": d.source_episodes} for d in demos]
        (out / LH_META).write_text(json.dumps({**meta, "request": request, "demos": outcomes}, indent=1))
    return root
