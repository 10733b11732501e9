"""A rerun recording (``.rrd``) of a few DPA episodes per PA: robot links, the PA's object and target, rewards.

Open it with ``rerun path/to/demos.rrd``. Episodes play one after another on the ``step`` timeline; the
``episode_frame`` timeline restarts at 0 for each, and a text log names each episode as it starts.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import rerun as rr

from maptca.data.dpa import load_dpa, read_columns, read_dpa_meta
from maptca.data.features import OBS_ENV_STATE, OBS_STATE, REWARD
from maptca.sim.robot import ARMS, NUM_ACTUATORS
from maptca.viz.kinematics import RobotKinematics, atomic_recording


def select_episodes(rows: list[dict], per_pa: int) -> list[dict]:
    """Up to `per_pa` episodes of each PA, alternating arms, in dataset order."""
    by_pa_arm: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in rows:
        by_pa_arm[(r["pa"], r["arm"])].append(r)
    chosen = []
    for pa in sorted({r["pa"] for r in rows}):
        queues = [by_pa_arm[(pa, arm)] for arm in ARMS if by_pa_arm[(pa, arm)]]
        picked, i = [], 0
        while len(picked) < per_pa and any(queues):
            q = queues[i % len(queues)]
            if q:
                picked.append(q.pop(0))
            i += 1
        chosen.extend(picked)
    return sorted(chosen, key=lambda r: r["episode_index"])


def write_dpa_recording(dataset_root: str | Path, out_path: str | Path, per_pa: int = 2) -> dict:
    """Writes the recording of `per_pa` episodes per PA of the DPA at `dataset_root` to `out_path` (atomically).

    Returns what was logged: ``{"path", "episodes": [episode indices], "frames"}``.
    """
    if per_pa < 1:
        raise ValueError(f"per_pa must be >= 1; got {per_pa}")
    out_path = Path(out_path).resolve()
    _, rows = read_dpa_meta(dataset_root)
    chosen = select_episodes(rows, per_pa)
    data = read_columns(load_dpa(dataset_root), "episode_index", OBS_STATE, OBS_ENV_STATE, REWARD)
    episode_of = data["episode_index"].reshape(-1)
    state, env_state, reward = data[OBS_STATE], data[OBS_ENV_STATE], data[REWARD].reshape(-1)

    kin: dict[str, RobotKinematics] = {}
    step = 0
    with atomic_recording(out_path, "maptca_dpa") as rec:
        for row in chosen:
            k = kin.setdefault(row["task"], RobotKinematics(row["task"]))
            idx = np.flatnonzero(episode_of == row["episode_index"])
            title = f"episode {row['episode_index']}: {row['language']} ({row['task']}, seed {row['seed']})"
            for t, i in enumerate(idx):
                rec.set_time("step", sequence=step)
                rec.set_time("episode_frame", sequence=t)
                if t == 0:
                    rec.log("episode", rr.TextLog(title))
                k.log(rec, state[i, :NUM_ACTUATORS])
                rec.log("world/object", rr.Points3D(env_state[i, :3], radii=0.03, colors=(40, 200, 90),
                                                    labels=row["object"]))
                if row["target"]:
                    rec.log("world/target", rr.Points3D(env_state[i, 7:10], radii=0.04, colors=(200, 200, 40),
                                                        labels=row["target"]))
                else:
                    rec.log("world/target", rr.Clear(recursive=False))
                rec.log(f"reward/{row['pa']}", rr.Scalars(float(reward[i])))
                step += 1
    return {"path": str(out_path), "episodes": [int(r["episode_index"]) for r in chosen], "frames": step}
