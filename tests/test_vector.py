"""VectorEnv: shapes, seeding, equality with a single env, action checks, auto-reset and worker errors."""

import numpy as np
import pytest

from maptca.sim.env import BimanualEnv, EnvConfig
from maptca.sim.vector import VectorEnv

N, WORKERS, STEPS = 4, 2, 3
CFG = EnvConfig(task="lh1", action_mode="task")


def _actions(n_steps: int = STEPS) -> np.ndarray:
    """(steps, N, 14) small task-space commands, different per env, so IK runs."""
    rng = np.random.default_rng(0)
    a = rng.uniform(-0.004, 0.004, (n_steps, N, 14))
    a[..., 3:6] = a[..., 10:13] = 0.0
    a[..., 6] = a[..., 13] = 0.2
    return a


def _rollout(venv: VectorEnv, seed: int = 7):
    obs, _ = venv.reset(seed=seed)
    out = [obs]
    for a in _actions():
        out.append(venv.step(a)[0])
    return out


@pytest.fixture(scope="module")
def venv():
    with VectorEnv(CFG, N, num_workers=WORKERS) as v:
        yield v


def test_reset_and_step_shapes(venv):
    obs, infos = venv.reset(seed=0)
    assert obs["state"].shape == (N, 88)
    assert obs["environment_state"].shape == (N, 14)
    assert len(infos) == N and "pa_done" in infos[0]
    obs, rew, term, trunc, infos = venv.step(np.zeros((N, 14)))
    assert obs["state"].shape == (N, 88)
    assert rew.shape == term.shape == trunc.shape == (N,)
    assert term.dtype == bool and trunc.dtype == bool
    assert len(infos) == N


def test_same_seed_same_observations_and_equal_to_single_env(venv):
    first = _rollout(venv)
    with VectorEnv(CFG, N, num_workers=WORKERS) as other:
        second = _rollout(other)
    for a, b in zip(first, second):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    # env i of the vector env is a BimanualEnv seeded seed + i, stepped with row i of the actions
    acts = _actions()
    for i in range(N):
        env = BimanualEnv(CFG)
        obs, _ = env.reset(seed=7 + i)
        np.testing.assert_array_equal(obs["state"], first[0]["state"][i])
        for t in range(STEPS):
            obs = env.step(acts[t, i])[0]
            for k in obs:
                np.testing.assert_array_equal(obs[k], first[t + 1][k][i])
    # different seeds give different scenes
    assert not np.array_equal(first[0]["environment_state"][0], first[0]["environment_state"][1])


def test_in_process_mode_matches_workers(venv):
    first = _rollout(venv)
    with VectorEnv(CFG, N, num_workers=0) as local:
        second = _rollout(local)
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a["state"], b["state"])


def test_wrong_action_shape_raises(venv):
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(4, 14\).*\(4, 44\)"):
        venv.step(np.zeros((4, 44)))
    with pytest.raises(ValueError, match=r"\(4, 14\).*\(14,\)"):
        venv.step(np.zeros(14))
    venv.step(np.zeros((N, 14)))   # still usable afterwards


def test_auto_reset_on_truncation():
    with VectorEnv(EnvConfig(task="lh1", action_mode="task", max_steps=3), N, num_workers=WORKERS) as v:
        obs0, _ = v.reset(seed=3)
        for t in range(3):
            obs, _, term, trunc, infos = v.step(np.tile([0, 0, 0.01, 0, 0, 0, 0] * 2, (N, 1)))
            if t < 2:
                assert not trunc.any()
                assert all("final_observation" not in i for i in infos)
        assert trunc.all() and not term.any()
        for i, info in enumerate(infos):
            final = info["final_observation"]
            assert final["state"].shape == (88,)
            assert "pa_done" in info["final_info"]
            # the final observation is the moved arm; the returned one is a fresh episode near home
            assert not np.allclose(final["state"], obs["state"][i])
        np.testing.assert_allclose(obs["state"][:, :44], obs0["state"][:, :44], atol=0.02)
        obs, _, _, trunc, _ = v.step(np.zeros((N, 14)))
        assert not trunc.any()


def test_worker_error_raises_runtime_error_with_traceback():
    v = VectorEnv(CFG, 2, num_workers=2)
    v.reset(seed=0)
    bad = np.zeros((2, 14))
    bad[1, 0] = np.nan
    with pytest.raises(RuntimeError) as e:
        v.step(bad)
    msg = str(e.value)
    assert "worker 1" in msg and "Traceback" in msg and "non-finite" in msg
    assert v.closed
    with pytest.raises(RuntimeError, match="closed"):
        v.step(np.zeros((2, 14)))


def test_bad_arguments():
    with pytest.raises(ValueError, match="num_workers"):
        VectorEnv(CFG, 2, num_workers=3)
    with pytest.raises(ValueError, match="num_envs"):
        VectorEnv(CFG, 0)
