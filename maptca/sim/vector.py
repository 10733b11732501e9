"""N environments stepped in parallel worker processes, for closed-loop policy rollouts and data collection.

Why workers own several envs: one env step here costs a few milliseconds of MuJoCo physics plus IK, while
a round trip through a pipe costs tens of microseconds plus pickling. Gymnasium's ``AsyncVectorEnv`` runs
one process per env, so on a 2-core machine 8 envs mean 8 processes fighting over 2 cores and 8 messages
per step. Here each of ``num_workers`` (default ``min(2, N)``) processes owns a contiguous chunk of envs and
steps them all on one message, so IPC and context switches are amortised over the chunk and the process
count matches the cores. The calling process is one of the workers (it steps chunk 0 while the subprocesses
step theirs): a caller that only waited would cost a wake-up per step and leave a core idle. ``mujoco.rollout`` (and the batch API) would parallelise physics on threads, but it
needs the whole control sequence in advance (open loop); a policy chooses each action from the last
observation (closed loop) and our step also runs IK and predicates in Python, so processes it is.

Auto-reset follows the gymnasium "same step" convention: when env i terminates or truncates, the returned
observation row i is already the first observation of its next episode, and ``infos[i]`` holds
``"final_observation"`` and ``"final_info"`` of the episode that ended. ``num_workers=0`` runs all envs in
this process (same code path, easy to debug).
"""

from __future__ import annotations

import multiprocessing as mp
import multiprocessing.connection
import time
import traceback
from typing import Any, Sequence

import gymnasium as gym
import numpy as np

EnvFactory = Any   # an EnvConfig, or a picklable zero-argument callable returning a gymnasium env


def _make_env(factory: EnvFactory) -> gym.Env:
    from maptca.sim.env import BimanualEnv, EnvConfig

    if isinstance(factory, EnvConfig):
        return BimanualEnv(factory)
    if callable(factory):
        return factory()
    raise TypeError(f"env factory must be an EnvConfig or a zero-argument callable; got {type(factory).__name__}")


def _stack(obs: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([o[k] for o in obs]) for k in obs[0]}


class _Chunk:
    """The envs one worker owns; every method works on the whole chunk and returns stacked arrays."""

    def __init__(self, factory: EnvFactory, n: int):
        self.envs = [_make_env(factory) for _ in range(n)]

    def spaces(self):
        e = self.envs[0]
        return e.observation_space, e.action_space

    def reset(self, seeds: Sequence[int | None]):
        out = [e.reset(seed=s) for e, s in zip(self.envs, seeds)]
        return _stack([o for o, _ in out]), [i for _, i in out]

    def step(self, actions: np.ndarray):
        obs, rew, term, trunc, infos = [], [], [], [], []
        for e, a in zip(self.envs, actions):
            o, r, te, tr, info = e.step(a)
            if te or tr:
                info = {"final_observation": o, "final_info": info}
                o, reset_info = e.reset()
                info.update(reset_info)
            obs.append(o)
            rew.append(r)
            term.append(te)
            trunc.append(tr)
            infos.append(info)
        return _stack(obs), np.array(rew, dtype=float), np.array(term), np.array(trunc), infos

    def close(self):
        for e in self.envs:
            e.close()


SPIN_SECONDS = 0.002   # how long a side polls before it blocks: a blocked process costs a wake-up per step


def _wait_briefly_spinning(conn) -> None:
    """Returns when conn has data: polls for up to SPIN_SECONDS (the next message is usually that close
    in lockstep stepping), then blocks, so an idle vector env does not hold a core."""
    end = time.perf_counter() + SPIN_SECONDS
    while time.perf_counter() < end:
        if conn.poll(0):
            return
    conn.poll(None)


def _worker(conn, factory: EnvFactory, n: int) -> None:
    chunk = None
    try:
        chunk = _Chunk(factory, n)
        conn.send(("ok", chunk.spaces()))
        while True:
            _wait_briefly_spinning(conn)
            cmd, payload = conn.recv()
            if cmd == "close":
                break
            conn.send(("ok", getattr(chunk, cmd)(payload)))
    except (KeyboardInterrupt, EOFError):
        pass
    except BaseException:  # noqa: BLE001 - the parent re-raises it with the traceback text
        try:
            conn.send(("error", traceback.format_exc()))
        except (BrokenPipeError, OSError):
            pass
    finally:
        if chunk is not None:
            chunk.close()
        conn.close()


class VectorEnv:
    """``num_envs`` copies of one env, in ``num_workers`` processes (0: in this process).

    Args:
        env_factory: an `EnvConfig` (a `BimanualEnv` is built from it in each worker) or a picklable
            zero-argument callable that returns an env (a module-level function or ``functools.partial``).
        num_envs: N.
        num_workers: processes that step envs, this one included (it steps chunk 0; ``num_workers - 1``
            subprocesses step the rest); default ``min(2, N)``; 0 or 1 steps every env in this process.
        start_method: multiprocessing start method; "spawn" (default) is safe with torch and threads.
    """

    def __init__(self, env_factory: EnvFactory, num_envs: int, num_workers: int | None = None,
                 start_method: str = "spawn"):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1; got {num_envs}")
        num_workers = min(2, num_envs) if num_workers is None else num_workers
        if not 0 <= num_workers <= num_envs:
            raise ValueError(f"num_workers must be in [0, num_envs={num_envs}]; got {num_workers}")
        self.num_envs, self.num_workers = num_envs, num_workers
        self.closed = False
        self._reset_done = False
        self._conns: list = []
        self._procs: list = []
        self._local: _Chunk | None = None
        if num_workers == 0:
            self._local = _Chunk(env_factory, num_envs)
            self._sizes = [num_envs]
            self.single_observation_space, self.single_action_space = self._local.spaces()
            return
        self._sizes = [len(c) for c in np.array_split(np.arange(num_envs), num_workers)]
        # this process steps chunk 0 itself while the subprocesses step the others: a worker that only waited
        # would add a wake-up per step and leave a core idle
        self._local = _Chunk(env_factory, self._sizes[0])
        ctx = mp.get_context(start_method)
        for k, n in enumerate(self._sizes[1:], start=1):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker, args=(child, env_factory, n), name=f"VectorEnv-worker-{k}",
                            daemon=True)
            p.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(p)
        try:
            spaces = [self._local.spaces()] + self._gather()
        except BaseException:
            self.close()
            raise
        self.single_observation_space, self.single_action_space = spaces[0]

    # --- gymnasium-style API -----------------------------------------------------------------------------
    def reset(self, *, seed: int | Sequence[int] | None = None):
        """Resets every env; env i gets seed ``seed + i`` (or ``seed[i]``). Returns (obs (N, ...), infos)."""
        if seed is None:
            seeds = [None] * self.num_envs
        elif np.isscalar(seed):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset needs one seed per env ({self.num_envs}); got {len(seeds)}")
        parts = self._call("reset", self._split(seeds))
        self._reset_done = True
        return _stack_chunks([p[0] for p in parts]), [i for p in parts for i in p[1]]

    def step(self, actions):
        """Steps every env with its row of ``actions`` (N, A); envs that end are reset automatically."""
        if not self._reset_done:
            raise RuntimeError("VectorEnv.step() called before reset()")
        expected = (self.num_envs, *self.single_action_space.shape)
        a = np.asarray(actions, dtype=float)
        if a.shape != expected:
            raise ValueError(f"actions must have shape {expected} (num_envs, action dim); got shape {a.shape}")
        parts = self._call("step", self._split(a))
        obs = _stack_chunks([p[0] for p in parts])
        rew, term, trunc = (np.concatenate([p[j] for p in parts]) for j in (1, 2, 3))
        return obs, rew, term, trunc, [i for p in parts for i in p[4]]

    @property
    def worker_pids(self) -> list[int]:
        """Process ids of the worker subprocesses (chunk 0 runs in this process)."""
        return [p.pid for p in self._procs]

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self._local is not None:
            self._local.close()
        for c in self._conns:
            try:
                c.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for p in self._procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
                p.join(timeout=1)
        for c in self._conns:
            c.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    # --- internals -----------------------------------------------------------------------------------------
    def _split(self, items):
        out, i = [], 0
        for n in self._sizes:
            out.append(items[i:i + n])
            i += n
        return out

    def _call(self, cmd: str, payloads: list) -> list:
        if self.closed:
            raise RuntimeError("VectorEnv is closed")
        for k, (c, p) in enumerate(zip(self._conns, payloads[1:])):
            try:
                c.send((cmd, p))
            except (BrokenPipeError, OSError):
                self._died(k)
        try:
            local = getattr(self._local, cmd)(payloads[0])
        except Exception:  # noqa: BLE001 - reported like a worker's error, with its traceback
            tb = traceback.format_exc()
            self.close()
            raise RuntimeError(f"VectorEnv worker 0 (envs {self._env_range(0)}, in this process) raised:\n{tb}") from None
        return [local] + self._gather()

    def _gather(self) -> list:
        results = []
        for k, c in enumerate(self._conns):
            # wait for the reply or the worker's death, whichever comes first (a short spin, then block)
            end = time.perf_counter() + SPIN_SECONDS
            while time.perf_counter() < end and not c.poll(0):
                pass
            if not c.poll(0):
                mp.connection.wait([c, self._procs[k].sentinel])
            try:
                status, value = c.recv() if c.poll() else ("dead", None)
            except (EOFError, OSError):
                status, value = "dead", None
            if status == "error":
                self.close()
                raise RuntimeError(f"VectorEnv worker {k + 1} (envs {self._env_range(k + 1)}) raised:\n{value}")
            if status == "dead":
                self._died(k)
            results.append(value)
        return results

    def _died(self, k: int):
        """Worker process k (it steps chunk k + 1) is gone."""
        p = self._procs[k]
        p.join(timeout=1)
        self.close()
        raise RuntimeError(
            f"VectorEnv worker {k + 1} (envs {self._env_range(k + 1)}) died with exit code {p.exitcode} before sending a "
            "traceback: killed, crashed in native code, or failed while starting (see its stderr; with the 'spawn' "
            "start method the main script must guard its code with `if __name__ == '__main__':`)")

    def _env_range(self, k: int) -> str:
        lo = sum(self._sizes[:k])
        return f"{lo}..{lo + self._sizes[k] - 1}"


def _stack_chunks(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
