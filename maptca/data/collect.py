"""Runs the recording sessions of the DPA, in parallel worker processes, and yields their demos in order."""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Iterator, Sequence

from tqdm.auto import tqdm

from maptca.data.recorder import CameraConfig, PADemo, SessionRecorder, record_job
from maptca.data.sessions import Session, recording_sessions


def recording_jobs(rounds: int, seed: int, sessions: Sequence[Session] | None = None) -> list[tuple[Session, int]]:
    """(session, seed) of every run: `rounds` rounds of every session, each run with its own seed."""
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1; got {rounds}")
    sessions = tuple(recording_sessions() if sessions is None else sessions)
    return [(s, seed + r * len(sessions) + i) for r in range(rounds) for i, s in enumerate(sessions)]


def collect_demos(jobs: Sequence[tuple[Session, int]], workers: int = 2, camera: CameraConfig | None = None,
                  control_dt: float = 0.04, progress: bool = True) -> Iterator[PADemo]:
    """Yields the demos of every job, in job order (so a dataset's episode order does not depend on `workers`).

    Args:
        jobs: from `recording_jobs`.
        workers: processes that simulate (0: this process). The caller consumes (e.g. writes the dataset)
            while the workers simulate the next jobs.
        camera: render a camera stream into every frame.
        control_dt: s per control step.
        progress: show a tqdm bar of sessions.
    """
    if workers < 0:
        raise ValueError(f"workers must be >= 0; got {workers}")
    full = [(s, seed, camera, control_dt) for s, seed in jobs]
    bar = tqdm(total=len(full), desc="DPA sessions", unit="session", disable=not progress)
    try:
        if workers == 0:
            recorder = SessionRecorder(control_dt, camera)
            try:
                for s, seed in jobs:
                    yield from recorder.record(s, seed)
                    bar.update()
            finally:
                recorder.close()
            return
        # spawn: safe next to torch and threads; workers keep their compiled envs from job to job
        with mp.get_context("spawn").Pool(workers) as pool:
            for demos in pool.imap(record_job, full, chunksize=1):
                yield from demos
                bar.update()
    finally:
        bar.close()
