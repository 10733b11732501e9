"""A rerun recording (``.rrd``) of evaluation episodes: the robot, the task's objects, the PA each arm is on
and when each PA succeeded, so that a failure can be seen where it happens.

Open it with ``rerun path/to/episodes.rrd``. Episodes play one after another on the ``step`` timeline
(``episode_frame`` restarts at 0 for each); ``plan/<step>`` is 0 until that PA succeeded, then 1;
``active/<arm>`` is the index of the plan step the arm is on (-1: none); a text log marks every PA start,
success, and the episode's outcome.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import rerun as rr

from maptca.eval.rollout import EpisodeTrace
from maptca.viz.kinematics import RobotKinematics, atomic_recording

OBJECT_COLOR = (40, 200, 90)


def write_eval_recording(episodes: Sequence[tuple[str, EpisodeTrace]], out_path: str | Path) -> dict:
    """Writes `(label, trace)` episodes to `out_path` atomically; returns ``{"path", "episodes", "frames"}``."""
    if not episodes:
        raise ValueError("write_eval_recording needs at least one episode")
    out_path = Path(out_path).resolve()
    kin: dict[str, RobotKinematics] = {}
    step = 0
    with atomic_recording(out_path, "maptca_eval") as rec:
        for label, tr in episodes:
            k = kin.setdefault(tr.task, RobotKinematics(tr.task))
            index = {key: i for i, key in enumerate(tr.plan_keys)}
            prev_active: dict[str, str | None] = {}
            prev_done = [False] * len(tr.plan_keys)
            for t in range(len(tr.reward)):
                rec.set_time("step", sequence=step)
                rec.set_time("episode_frame", sequence=t)
                if t == 0:
                    rec.log("episode", rr.TextLog(f"{label}: seed {tr.seed}"))
                k.log(rec, tr.qpos[t])
                rec.log("world/objects", rr.Points3D(tr.body_pos[t], radii=0.025, colors=OBJECT_COLOR, labels=tr.bodies))
                for arm, key in tr.active[t].items():
                    if key != prev_active.get(arm):
                        rec.log("episode", rr.TextLog(f"{arm} arm starts {key}" if key else f"{arm} arm idle"))
                    rec.log(f"active/{arm}", rr.Scalars(float(index[key]) if key else -1.0))
                prev_active = dict(tr.active[t])
                for key, i in index.items():
                    ok = bool(tr.done[t, i])
                    if ok and not prev_done[i]:
                        rec.log("episode", rr.TextLog(f"{key} succeeded"))
                    rec.log(f"plan/{key}", rr.Scalars(float(ok)))
                    prev_done[i] = ok
                rec.log("reward", rr.Scalars(float(tr.reward[t])))
                step += 1
            failed = [key for key, i in index.items() if not tr.done[-1, i]]
            rec.log("episode", rr.TextLog(f"{label}: " + ("every PA succeeded" if not failed
                                                          else f"failed: {', '.join(failed)}"),
                                          level=rr.TextLogLevel.INFO if not failed else rr.TextLogLevel.WARN))
    return {"path": str(out_path), "episodes": [f"{label} seed {tr.seed}" for label, tr in episodes], "frames": step}
