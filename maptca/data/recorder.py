"""Records PA demonstrations: runs a recording session with the scripted operator and cuts it into demos.

Each demo is PA-centric: besides the whole robot state and action, its environment state is the pose of the
PA's object and of its target, so demos of one PA line up across the task scenes they were recorded in.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field

import numpy as np

from maptca.data.pa_specs import pa_language
from maptca.data.sessions import Session
from maptca.sim.env import BimanualEnv, EnvConfig
from maptca.teleop.scripted import ScriptedOperator

log = logging.getLogger(__name__)

CAMERA = "front"
IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])


@dataclass
class PADemo:
    """One primitive-action demonstration (T frames)."""

    pa: str
    arm: str
    body: str            # the scene body, e.g. "obj_a"
    object: str          # what it is, e.g. "apple" (the body name for fixtures: "drawer", "kettle")
    target: str | None
    task: str            # the LH task scene it was recorded in
    session: str
    seed: int
    success: bool
    language: str
    state: np.ndarray              # (T, 88) joint positions then velocities, at the step's start
    environment_state: np.ndarray  # (T, 14) object pose then target pose (position, quaternion w-x-y-z)
    action: np.ndarray             # (T, 44) joint targets sent
    command: np.ndarray            # (T, 14) the task-space command that produced them
    reward: np.ndarray             # (T,) sparse PA reward of the resulting state
    start_frame: int               # index of the first frame in the session
    images: np.ndarray | None = field(default=None, repr=False)   # (T, H, W, 3) uint8, camera on

    @property
    def length(self) -> int:
        return int(self.state.shape[0])


@dataclass(frozen=True)
class CameraConfig:
    """Optional rendered stream; off unless given."""

    width: int = 128
    height: int = 96
    camera: str = CAMERA


class SessionRecorder:
    """Runs sessions and returns their demos; keeps one env per scene configuration (compiling is slow)."""

    def __init__(self, control_dt: float = 0.04, camera: CameraConfig | None = None):
        self.control_dt = control_dt
        self.camera = camera
        self._envs: dict[EnvConfig, BimanualEnv] = {}

    def env_for(self, session: Session, objects: tuple[str, ...]) -> BimanualEnv:
        cfg = EnvConfig(task=session.task, objects=objects, action_mode="task", track_pa=False,
                        control_dt=self.control_dt, drawer_start=session.drawer_start)
        if cfg not in self._envs:
            self._envs[cfg] = BimanualEnv(cfg)
        return self._envs[cfg]

    def record(self, session: Session, seed: int) -> list[PADemo]:
        """Runs `session` on a scene randomised from `seed`; returns one demo per step (failed ones included,
        with ``success=False``)."""
        rng = np.random.default_rng(seed)
        env = self.env_for(session, session.sample_objects(rng))
        env.reset(seed=seed)
        extras = None
        if self.camera is not None:
            cam = self.camera
            extras = lambda: {"image": env.render(cam.camera, cam.width, cam.height)}   # noqa: E731
        episode = ScriptedOperator(env, frame_extras=extras).run_steps(session.steps)
        demos = []
        names = dict(zip(("obj_a", "obj_b"), env.objects))
        bodies = env.h.task_bodies
        for step in session.steps:
            # the frames recorded while this step's skill ran are those that evaluated its predicate
            idx = [i for i, f in enumerate(episode.frames) if step.key in f.get("checks", {})]
            if not idx:
                log.warning("session %s seed %d: step %s recorded no frame", session.name, seed, step.key)
                continue
            frames = [episode.frames[i] for i in idx]
            obj = names.get(step.body, step.body)
            env_state = np.stack([_object_and_target(env, f["environment_state"], bodies, step.body, step.target)
                                  for f in frames])
            demos.append(PADemo(
                pa=step.pa, arm=step.arm, body=step.body, object=obj, target=step.target, task=session.task,
                session=session.name, seed=seed, success=bool(episode.pa_results.get(step.key, False)),
                language=pa_language(step.pa, step.arm, obj, step.target),
                state=np.stack([f["state"] for f in frames]), environment_state=env_state,
                action=np.stack([f["action"] for f in frames]), command=np.stack([f["command"] for f in frames]),
                reward=np.array([float(f["checks"][step.key]) for f in frames]), start_frame=idx[0],
                images=np.stack([f["image"] for f in frames]) if self.camera is not None else None,
            ))
        return demos

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


def _object_and_target(env: BimanualEnv, env_state: np.ndarray, bodies: tuple[str, ...], body: str,
                       target: str | None) -> np.ndarray:
    """(14,): the object's pose then the target's (a task body's pose, or a fixed region's centre; zeros when
    the PA has no target)."""
    poses = env_state.reshape(len(bodies), 7)
    obj = poses[bodies.index(body)]
    if target is None:
        tgt = np.zeros(7)
    elif target in bodies:
        tgt = poses[bodies.index(target)]
    else:
        # bowl, zones and the pour spot do not move: their region centre is their pose
        tgt = np.concatenate([env.pred.region(target).centre, IDENTITY_QUAT])
    return np.concatenate([obj, tgt])


def record_job(job: tuple[Session, int, CameraConfig | None, float]) -> list[PADemo]:
    """Pool entry point: records one (session, seed); the recorder (and its env cache) lives per process."""
    session, seed, camera, control_dt = job
    recorder = _process_recorder(camera, control_dt)
    return recorder.record(session, seed)


@functools.lru_cache(maxsize=2)
def _process_recorder(camera: CameraConfig | None, control_dt: float) -> SessionRecorder:
    """One recorder per worker process, so its compiled envs survive from job to job."""
    return SessionRecorder(control_dt, camera)
