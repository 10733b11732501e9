"""Env API: determinism, randomisation, validation errors, the scene descriptor."""

import numpy as np
import pytest

from maptca.sim.env import BimanualEnv, EnvConfig, Randomization
from maptca.sim.objects import SEEN, UNSEEN, get_object, is_seen


def _rollout(seed, steps=15):
    env = BimanualEnv(EnvConfig(task="lh1", action_mode="task"))
    obs, _ = env.reset(seed=seed)
    traj = [obs["environment_state"].copy()]
    cmd = np.zeros(14)
    cmd[2], cmd[9], cmd[6] = -0.004, -0.004, 0.5
    for _ in range(steps):
        obs, *_ = env.step(cmd)
        traj.append(np.concatenate([obs["state"], obs["environment_state"]]))
    return traj, env


def test_same_seed_same_trajectory_and_different_seed_differs():
    a, env_a = _rollout(3)
    b, _ = _rollout(3)
    c, _ = _rollout(4)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a[0], c[0])
    assert env_a.delay in range(0, 4)


def test_an_unstable_simulation_truncates_the_episode_without_reward_or_latched_steps():
    env = BimanualEnv(EnvConfig(task="lh1", action_mode="task"), reward_fn=lambda e: (1.0, {"r": 1.0}))
    env.reset(seed=0)
    _, reward, term, trunc, info = env.step(np.zeros(14))
    assert (reward, term, trunc) == (1.0, False, False) and "sim_unstable" not in info
    env.pa_done[env.plan[0].key] = True          # a step done before the blow-up stays done, nothing more latches
    env.data.qvel[-1] = np.nan                    # an object's velocity blows up: MuJoCo resets the state
    _, reward, term, trunc, info = env.step(np.zeros(14))
    assert info["sim_unstable"] and (reward, term, trunc) == (0.0, False, True)
    assert info["pa_done"] == {s.key: s is env.plan[0] for s in env.plan} and info["pa_success"] == {}
    env.reset(seed=0)                             # a new episode starts stable
    assert not env.sim_unstable() and "sim_unstable" not in env.step(np.zeros(14))[4]


def test_randomisation_moves_objects_and_scales_friction_and_mass_within_bounds():
    env = BimanualEnv(EnvConfig(task="lh1"))
    nominal_mass = env._nominal_mass.copy()
    positions = []
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        positions.append(obs["environment_state"][:2].copy())
        b = env.h.body_id["obj_a"]
        assert 0.85 <= env.model.body_mass[b] / nominal_mass[b] <= 1.15
    spread = np.ptp(np.array(positions), axis=0)
    assert np.all(spread > 1e-3) and np.all(spread <= 0.04 + 1e-6)


def test_bad_inputs_raise_errors_that_name_the_value_and_the_choices():
    with pytest.raises(ValueError, match="unknown task 'lh9'.*lh1"):
        EnvConfig(task="lh9")
    with pytest.raises(ValueError, match="unknown object 'banana'.*apple"):
        EnvConfig(task="lh1", objects=("banana", "apple"))
    with pytest.raises(ValueError, match="action_mode"):
        EnvConfig(action_mode="torque")
    with pytest.raises(ValueError, match=r"friction"):
        Randomization(friction=(1.2, 0.8))
    with pytest.raises(ValueError, match=r"drawer_start.*0.22.*0.5"):
        BimanualEnv(EnvConfig(task="lh2", drawer_start=0.5))
    env = BimanualEnv(EnvConfig(task="lh1"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(44,\).*\(43,\)"):
        env.step(np.zeros(43))
    bad = env.data.ctrl[env.h.robot.actuator].copy()
    bad[5] = np.nan
    with pytest.raises(ValueError, match=r"non-finite entries at indices \[5\]"):
        env.step(bad)
    with pytest.raises(ValueError, match="numeric array"):
        env.step("forward")


def test_scene_descriptor_names_objects_sizes_poses_and_targets():
    env = BimanualEnv(EnvConfig(task="lh1", objects=("pear", "peach")))
    env.reset(seed=0)
    d = env.scene_descriptor()
    assert d["request"] == "Relocate two objects in the bowl."
    names = [o["name"] for o in d["objects"]]
    assert names == ["pear", "peach"]
    assert d["objects"][0]["half_extents"] == list(get_object("pear").half_extents)
    assert "bowl" in d["targets"] and d["robot"]["dof"] == 44


def test_seen_and_unseen_split_is_disjoint_and_covers_the_catalogue():
    for kind in ("fruit", "household"):
        assert not set(SEEN[kind]) & set(UNSEEN[kind])
        assert len(SEEN[kind]) + len(UNSEEN[kind]) == 6
    assert is_seen("apple") and not is_seen("strawberry")
