"""The TCA policy: shapes, the plan padding masks, config validation, the DA-PPO loss terms (eqs. 4 and 5) and
GAE against hand-computed numbers, BC overfitting a tiny demo set, and the action conversion (target pose ->
task-space command)."""

from __future__ import annotations

import math
import re

import mujoco
import numpy as np
import pytest
import torch

from maptca.policy.action import ACTION_DIM, PER_ARM, command_from_action, pose_action, rot6d_to_mat
from maptca.policy.config import TCAConfig
from maptca.policy.features import windows
from maptca.policy.inference import forward_fixed_rows
from maptca.policy.tca import TCAPolicy
from maptca.train.bc import LOG_STD_RANGE, BCConfig, evaluate_loss, train_bc
from maptca.train.demos import Samples
from maptca.train.losses import clipped_policy_loss, demo_loss, encoder_value_loss, gae

# small but realistic: lh1 has 2 task bodies -> F = 7 * 2 + 1 + 2; a plan of 8 steps padded to 10
F, P, D, S_REAL = 17, 12, 19, 8
SIZES = dict(va_dim=F, plan_token_dim=P, demo_token_dim=D, max_plan_steps=10, demo_tokens=5, window=3,
             d_model=16, n_heads=2, ff_dim=32)


def _policy(seed: int = 0, **overrides) -> TCAPolicy:
    torch.manual_seed(seed)
    c = TCAConfig(**{**SIZES, **overrides})
    g = torch.Generator().manual_seed(seed + 1)
    plan = torch.randn(S_REAL, c.plan_token_dim, generator=g) if c.use_context else None
    demo = torch.randn(c.demo_tokens, c.demo_token_dim, generator=g) if c.use_context else None
    reward = torch.linspace(0, 5, c.demo_tokens) if c.use_context else None
    return TCAPolicy(c, torch.randn(F, generator=g), torch.rand(F, generator=g) + 0.5, plan, demo, reward,
                     torch.randn(ACTION_DIM, generator=g), torch.rand(ACTION_DIM, generator=g) + 0.1).eval()


def _inputs(B: int, seed: int = 2, S: int = SIZES["max_plan_steps"]):
    g = torch.Generator().manual_seed(seed)
    progress = torch.rand(B, S, 3, generator=g)
    progress[:, S_REAL:] = 0.0   # rows past the plan are zero, as pad_progress writes them
    return torch.randn(B, SIZES["window"], F, generator=g), progress, torch.rand(B, generator=g) * 5


# --- shapes and masks -------------------------------------------------------------------------------------------
def test_forward_shapes_with_and_without_context():
    pol = _policy()
    va, progress, r_now = _inputs(4)
    mean, value = pol(va, progress, r_now)
    assert mean.shape == (4, ACTION_DIM) and value.shape == (4,)
    assert torch.isfinite(mean).all() and torch.isfinite(value).all()
    assert pol.plan_steps == S_REAL and pol.plan_pad.tolist() == [False] * S_REAL + [True] * 2
    assert pol.env_action(mean).shape == (4, ACTION_DIM)
    torch.testing.assert_close(pol.normalize_action(pol.env_action(mean)), mean)
    d = pol.distribution(mean)
    assert d.sample().shape == (4, ACTION_DIM)

    bare = _policy(use_context=False, demo_token_dim=0)
    mean, value = bare(va)
    assert mean.shape == (4, ACTION_DIM) and value.shape == (4,)
    assert bare.plan_steps == 0 and not hasattr(bare, "pa")

    with pytest.raises(ValueError, match=r"va must have shape \(B, 3, 17\)"):
        pol(va[:, :2], progress, r_now)
    with pytest.raises(ValueError, match=r"progress must have shape \(4, 10, 3\)"):
        pol(va, progress[:, :S_REAL], r_now)
    with pytest.raises(ValueError, match=r"r_now must have shape \(4,\)"):
        pol(va, progress, None)
    with pytest.raises(ValueError, match=r"plan_static must have shape \(<= 10, 12\)"):
        TCAPolicy(TCAConfig(**SIZES), plan_static=torch.zeros(11, P))


def test_fixed_row_inference_gives_a_row_the_same_bits_whatever_the_number_of_rows_beside_it():
    """An env's action must not depend on num_envs: torch's CPU kernels round differently at different batch
    sizes (`maptca.policy.inference`)."""
    pol = _policy()
    va, progress, r_now = _inputs(13)
    mean13, value13 = forward_fixed_rows(pol, va, progress, r_now)
    assert mean13.shape == (13, ACTION_DIM) and value13.shape == (13,)
    for n in (1, 3, 8):   # fewer rows than a chunk, exactly one, and (13) one and a padded one
        mean, value = forward_fixed_rows(pol, va[:n], progress[:n], r_now[:n])
        assert torch.equal(mean, mean13[:n]) and torch.equal(value, value13[:n])
    last, _ = forward_fixed_rows(pol, va[12:], progress[12:], r_now[12:])
    assert torch.equal(last, mean13[12:])   # the row's position in its chunk does not matter either
    with torch.no_grad():   # and it is the policy's forward pass, not another function
        torch.testing.assert_close(mean13, pol(va, progress, r_now)[0])
    with pytest.raises(ValueError, match="at least one row"):
        forward_fixed_rows(pol, va[:0], progress[:0], r_now[:0])


@torch.no_grad()
def test_padded_plan_tokens_and_progress_rows_are_masked_real_ones_are_not():
    pol = _policy()
    va, progress, r_now = _inputs(3)
    mean, value = pol(va, progress, r_now)

    # a padded plan token's content and the progress rows past the plan do not change the output
    pol.plan_static[S_REAL:] = torch.randn(2, P) * 10
    p2 = progress.clone()
    p2[:, S_REAL:] = torch.rand(3, 2, 3) * 10
    m2, v2 = pol(va, p2, r_now)
    torch.testing.assert_close(m2, mean, atol=1e-6, rtol=0)
    torch.testing.assert_close(v2, value, atol=1e-6, rtol=0)

    # a real plan token does
    pol.plan_static[S_REAL - 1] += 1.0
    m3, v3 = pol(va, progress, r_now)
    assert (m3 - mean).abs().max() > 1e-4
    torch.testing.assert_close(v3, value)   # the critic sees the VA window only
    pol.plan_static[S_REAL - 1] -= 1.0

    # so does a real progress row, and R_LLM(o_t)
    p4 = progress.clone()
    p4[:, 0] = 1.0 - p4[:, 0]
    assert (pol(va, p4, r_now)[0] - mean).abs().max() > 1e-4
    assert (pol(va, progress, r_now + 1.0)[0] - mean).abs().max() > 1e-4

    # the batch rows are independent (the demo branch is shared, not mixed across the batch)
    m5, _ = pol(va[:1], progress[:1], r_now[:1])
    torch.testing.assert_close(m5, mean[:1], atol=1e-5, rtol=0)


@pytest.mark.parametrize("field, value", [
    ("va_dim", 0), ("window", True), ("d_model", 2.5), ("action_dim", -1), ("lh_layers", 0),
    ("pa_layers", -1), ("demo_token_dim", 0), ("dropout", 1.0), ("d_model", 17),
])
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=rf"TCAConfig\.{field}"):
        TCAConfig(**{**SIZES, field: value})


def test_config_without_context_needs_no_demo_tokens_and_round_trips():
    c = TCAConfig(va_dim=5, use_context=False)
    assert c.demo_token_dim == 0
    assert TCAConfig(**c.to_dict()) == c


def test_the_later_va_options_round_trip_and_are_left_out_of_the_dict_at_their_defaults():
    """Older checkpoints and run keys have no push_hands, hide_pushed or release_hands: at their defaults the dict
    is theirs, and it loads as them."""
    c = TCAConfig(**SIZES)
    assert "push_hands" not in c.to_dict() and TCAConfig(**c.to_dict()) == c and not c.push_hands
    on = TCAConfig(**SIZES, push_hands=True)
    assert on.to_dict()["push_hands"] is True and TCAConfig(**on.to_dict()) == on
    assert "hide_pushed" not in c.to_dict() and not c.hide_pushed
    hiding = TCAConfig(**SIZES, hide_pushed=True)
    assert hiding.to_dict()["hide_pushed"] is True and TCAConfig(**hiding.to_dict()) == hiding
    assert "release_hands" not in c.to_dict() and c.release_hands == ()
    releasing = TCAConfig(**SIZES, release_hands=["tray"])
    assert releasing.to_dict()["release_hands"] == ["tray"] and TCAConfig(**releasing.to_dict()) == releasing
    # a checkpoint from when it was a switch: True was every container that slides, False none
    assert TCAConfig(**SIZES, release_hands=True).release_hands == ("drawer", "tray")
    assert TCAConfig(**{**c.to_dict(), "release_hands": False}) == c
    with pytest.raises(ValueError, match=r"TCAConfig.release_hands must name containers .*; got \['bowl'\]"):
        TCAConfig(**SIZES, release_hands=["bowl"])
    with pytest.raises(ValueError,
                       match=r"push_hands and hide_pushed \(bc_checkpoint's config, TCAConfig\) cannot both be set"):
        TCAConfig(**SIZES, push_hands=True, hide_pushed=True)


def test_a_hidden_pose_is_left_out_of_the_demo_statistics_and_read_by_the_policy_as_their_mean():
    """hide_pushed writes a hidden pose as NaN: the VA mean and std are those of the frames that show it, and a
    policy with hide_pushed reads a hidden entry as that mean (its output is the one for the mean written in)."""
    from maptca.train.demos import DemoEpisode, build_context

    g = np.random.default_rng(0)
    frames = [g.normal(size=(6, F)) for _ in range(2)]
    frames[1][3:, :7] = np.nan            # body 0 hidden on the last 3 frames of the second demo
    eps = [DemoEpisode(f, np.zeros((6, S_REAL, 3)), np.zeros(6), np.zeros((6, ACTION_DIM))) for f in frames]
    ctx = build_context(eps, np.zeros((S_REAL, P)), demo_keyframes=2)
    seen = np.concatenate([frames[0], frames[1][:3]])
    np.testing.assert_allclose(ctx.va_mean[:7], seen[:, :7].mean(0), rtol=1e-5)
    np.testing.assert_allclose(ctx.va_std[:7], seen[:, :7].std(0), rtol=1e-5)
    np.testing.assert_allclose(ctx.va_mean[7:], np.concatenate(frames)[:, 7:].mean(0), rtol=1e-5)
    assert np.isfinite(ctx.demo_static).all()
    frames[1][:, 7] = np.nan
    with pytest.raises(ValueError, match=r"VA features \[7\] are hidden in every frame"):
        build_context([eps[1]], np.zeros((S_REAL, P)), demo_keyframes=2)

    pol = _policy(hide_pushed=True)
    va, progress, r_now = _inputs(2)
    hidden, at_mean = va.clone(), va.clone()
    hidden[0, 1:, :7] = float("nan")
    at_mean[0, 1:, :7] = pol.va_mean[:7]
    mean, value = pol(hidden, progress, r_now)
    assert torch.isfinite(mean).all() and torch.isfinite(value).all()
    torch.testing.assert_close((mean, value), pol(at_mean, progress, r_now))
    assert not torch.allclose(mean[0], pol(va, progress, r_now)[0][0])   # the hidden entries did count


def test_a_policy_reads_its_ignored_va_features_as_their_mean_and_round_trips_them():
    """va_ignored (the push expert's): whatever those features hold, the output is the one for their mean; every
    other feature still counts. Sorted, saved in the dict only when set (older run keys hold), checked."""
    pol = _policy(va_ignored=[16, 3, 4])
    assert pol.config.va_ignored == (3, 4, 16) and "va_ignored" not in TCAConfig(**SIZES).to_dict()
    assert TCAConfig(**pol.config.to_dict()) == pol.config and pol.config.to_dict()["va_ignored"] == [3, 4, 16]
    va, progress, r_now = _inputs(2)
    moved, at_mean, read = va.clone(), va.clone(), va.clone()
    moved[..., [3, 4, 16]] += 10.0
    at_mean[..., [3, 4, 16]] = pol.va_mean[[3, 4, 16]]
    read[..., 5] += 10.0
    out = pol(va, progress, r_now)
    torch.testing.assert_close(out, pol(moved, progress, r_now))
    torch.testing.assert_close(out, pol(at_mean, progress, r_now))
    assert not torch.allclose(out[0], pol(read, progress, r_now)[0])
    plain = _policy()
    plain.load_state_dict(pol.state_dict())   # the mask is the config's, not a weight: the state dicts match
    assert not torch.allclose(plain(moved, progress, r_now)[0], out[0])
    for bad in ([F], [-1], [2, 2], [True], "3"):
        with pytest.raises(ValueError, match=rf"TCAConfig.va_ignored must be distinct feature indices in \[0, "
                                             rf"va_dim {F}\); got {re.escape(repr(bad))}"):
            TCAConfig(**SIZES, va_ignored=bad)


# --- the loss terms against hand-computed numbers ---------------------------------------------------------------
def test_encoder_value_loss_is_eq4_by_hand():
    r = torch.tensor([[1.0, 0.0], [0.5, 2.0]])          # (T=2, N=2)
    v = torch.tensor([[0.5, 1.0], [0.0, 1.0]], requires_grad=True)
    nv = torch.tensor([[1.0, 0.0], [2.0, 0.0]], requires_grad=True)
    # gamma 0.5: TD errors 1 + .5 - .5 = 1, 0 + 0 - 1 = -1, .5 + 1 - 0 = 1.5, 2 + 0 - 1 = 1
    # sum of squares 1 + 1 + 2.25 + 1 = 5.25, over T = 2 steps: 2.625
    loss = encoder_value_loss(r, v, nv, 0.5)
    assert loss.item() == pytest.approx(2.625)
    loss.backward()
    # dL/dv = -2 td / T = -td; the bootstrapped target is fixed (semi-gradient)
    torch.testing.assert_close(v.grad, torch.tensor([[-1.0, 1.0], [-1.5, -1.0]]))
    assert nv.grad is None
    # a minibatch as M rows of N = 1 is the mean over its samples: (1 + 1 + 2.25 + 1) / 4
    flat = encoder_value_loss(r.reshape(-1, 1), v.detach().reshape(-1, 1), nv.detach().reshape(-1, 1), 0.5)
    assert flat.item() == pytest.approx(1.3125)


def test_demo_loss_is_eq5_demo_term_by_hand():
    mu = torch.tensor([[1.0, 2.0], [0.0, 0.0]])
    a_hat = torch.tensor([[0.0, 0.0], [1.0, -1.0]])
    # per pair, summed over dims: 1 + 4 = 5 and 1 + 1 = 2; mean 3.5; lambda 0.5: 1.75
    assert demo_loss(mu, a_hat, 0.5).item() == pytest.approx(1.75)
    assert demo_loss(mu, a_hat, 0.0).item() == 0.0
    assert demo_loss(a_hat, a_hat, 3.0).item() == 0.0


def test_clipped_policy_loss_by_hand():
    logp_new = torch.tensor([0.0, math.log(1.5), math.log(0.5)])
    logp_old = torch.zeros(3)
    adv = torch.tensor([1.0, 2.0, -1.0])
    # ratios 1, 1.5, 0.5; clip 0.2: max(-A r, -A clip(r)) = max(-1, -1) = -1; max(-3, -2.4) = -2.4;
    # max(0.5, 0.8) = 0.8; mean (-1 - 2.4 + 0.8) / 3
    loss, kl, clipfrac = clipped_policy_loss(logp_new, logp_old, adv, 0.2)
    assert loss.item() == pytest.approx(-2.6 / 3)
    assert clipfrac.item() == pytest.approx(2 / 3)
    assert kl.item() == pytest.approx(((0.5 - math.log(1.5)) + (-0.5 - math.log(0.5))) / 3)


def test_gae_by_hand():
    # env 0: terminates at t=1 (next value 0 there, the trace is cut), then a new episode bootstrapped from 4
    # env 1: never ends, every next value 1
    rewards = torch.tensor([[1.0, 0.0], [0.0, 0.0], [2.0, 0.0]])
    values = torch.tensor([[0.5, 0.0], [1.0, 0.0], [1.0, 0.0]])
    next_values = torch.tensor([[1.0, 1.0], [0.0, 1.0], [4.0, 1.0]])
    ended = torch.tensor([[False, False], [True, False], [False, False]])
    adv, ret = gae(rewards, values, next_values, ended, gamma=0.5, lam=0.5)
    # env 0: deltas 1 + .5 - .5 = 1, 0 + 0 - 1 = -1, 2 + 2 - 1 = 3; A2 = 3, A1 = -1 (cut), A0 = 1 + .25 * -1
    # env 1: deltas .5 each; A2 = .5, A1 = .5 + .25 * .5 = .625, A0 = .5 + .25 * .625 = .65625
    torch.testing.assert_close(adv, torch.tensor([[0.75, 0.65625], [-1.0, 0.625], [3.0, 0.5]]))
    torch.testing.assert_close(ret, adv + values)
    # lambda 0 is the one-step TD error; lambda 1 with gamma 1 the Monte-Carlo return minus the value
    adv0, _ = gae(rewards, values, next_values, ended, gamma=0.5, lam=0.0)
    torch.testing.assert_close(adv0, rewards + 0.5 * next_values - values)
    adv1, ret1 = gae(rewards[:2, :1], values[:2, :1], next_values[:2, :1], ended[:2, :1], gamma=1.0, lam=1.0)
    torch.testing.assert_close(ret1, torch.tensor([[1.0], [0.0]]))   # 1 + 0 and 0 (terminated)


# --- BC overfits a tiny demo set --------------------------------------------------------------------------------
def _tiny_demo(T: int = 48, S: int = 10) -> Samples:
    """One demo-shaped episode: two objects drifting toward a bowl, the time feature, phase clocks; actions are
    target poses near the objects and closures that switch at a plan step, as in LH#1; the plan progress
    advances step by step."""
    t = np.linspace(0, 1, T, dtype=np.float32)
    frames = np.zeros((T, F), np.float32)
    for k, (x0, y0) in enumerate([(0.45, 0.2), (0.45, -0.2)]):
        frames[:, 7 * k:7 * k + 3] = np.stack([x0 + 0.1 * t, y0 * (1 - t), 0.02 + 0.1 * np.sin(np.pi * t)], 1)
        frames[:, 7 * k + 3] = 1.0   # identity quaternion
    frames[:, 14] = t
    frames[:, 15] = (np.arange(T) % 12) / 100
    frames[:, 16] = (np.arange(T) % 16) / 100
    progress = np.zeros((T, S, 3), np.float32)
    active = np.minimum((t * S_REAL).astype(int), S_REAL - 1)
    progress[np.arange(T), active, 1] = 1.0
    for i in range(S_REAL):
        progress[active > i, i, 0] = 1.0
    r_now = (active + t).astype(np.float32)
    pose = np.zeros((T, 2, 7), np.float32)
    for k in range(2):
        pose[:, k, :3] = frames[:, 7 * k:7 * k + 3] + [0.0, 0.0, 0.05]
        yaw = 0.5 * t * (1 if k else -1)
        pose[:, k, 3], pose[:, k, 6] = np.cos(yaw / 2), np.sin(yaw / 2)
    closure = np.stack([(t > 0.3) & (t < 0.8), (t > 0.4) & (t < 0.9)], 1).astype(np.float32)
    action = pose_action(pose, closure)
    return Samples(*(torch.from_numpy(np.ascontiguousarray(x)) for x in
                     (windows(frames, SIZES["window"]), progress, r_now, action)))


def test_bc_overfits_a_tiny_demo_set(tmp_path):
    train = _tiny_demo()
    a = train.action
    mean, std = train.va[:, -1].mean(0), train.va[:, -1].std(0)
    torch.manual_seed(0)
    c = TCAConfig(**{**SIZES, "d_model": 32, "ff_dim": 64})
    g = torch.Generator().manual_seed(1)
    pol = TCAPolicy(c, mean, std, torch.randn(S_REAL, P, generator=g), torch.randn(5, D, generator=g),
                    torch.linspace(0, 8, 5), a.mean(0), a.std(0))
    cfg = BCConfig(epochs=20, batch_size=16, lr=3e-3, weight_decay=0.0, obs_noise=0.0, seed=0, threads=1)
    threads = torch.get_num_threads()
    try:
        result = train_bc(pol, train, train.take(slice(0, 0)), cfg, tmp_path / "state.pt", "tiny")
    finally:
        torch.set_num_threads(threads)   # train_bc sets the process-wide thread count
    losses = [r["losses/bc_train_loss"] for r in result.history]
    first, initial = losses[0], result.history[0]["initial_train_loss"]
    assert len(losses) == cfg.epochs and all(r["initial_train_loss"] == initial for r in result.history)
    assert initial > 5.0, initial      # ~ the 20 normalised action dims' variance, before training
    assert losses[-1] <= initial / 10 and losses[-1] <= first / 10, (initial, first, losses[-1])
    final_eval = evaluate_loss(pol, train)
    assert final_eval <= initial / 10, (initial, final_eval)
    assert math.isnan(result.final["losses/bc_val_loss"])   # empty validation split
    # the exploration std comes from the residuals, clamped to the range PPO explores in
    assert torch.all(pol.log_std >= LOG_STD_RANGE[0] - 1e-6) and torch.all(pol.log_std <= LOG_STD_RANGE[1] + 1e-6)
    assert (tmp_path / "state.pt").exists()


def test_pad_progress_appends_zero_rows_and_refuses_a_longer_plan():
    from maptca.policy.features import pad_progress

    p = np.random.default_rng(0).normal(size=(5, 3, 3))   # (T, S, 3)
    out = pad_progress(p, 8)
    assert out.shape == (5, 8, 3) and out.dtype == np.float32
    np.testing.assert_array_equal(out[:, :3], p.astype(np.float32))
    assert not out[:, 3:].any()
    with pytest.raises(ValueError, match="max_plan_steps=2"):
        pad_progress(p, 2)


# --- the action: target poses -> task-space commands ------------------------------------------------------------
def test_rot6d_to_mat_returns_a_rotation_matrix():
    rng = np.random.default_rng(0)
    for _ in range(20):
        R = rot6d_to_mat(rng.normal(size=6))
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_array_equal(R[:, 2], np.cross(R[:, 0], R[:, 1]))   # the written-out cross product
    # the first two columns of a rotation matrix give it back
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q)
    R = R.reshape(3, 3)
    np.testing.assert_allclose(rot6d_to_mat(np.concatenate([R[:, 0], R[:, 1]]) * 3.0), R, atol=1e-12)


def test_pose_action_then_command_reproduces_the_deltas():
    from maptca.sim.env import BimanualEnv, EnvConfig, Randomization
    from maptca.sim.robot import ARMS
    from maptca.sim.task_space import CMD_PER_ARM

    env = BimanualEnv(EnvConfig(task="lh1", action_mode="task", randomization=Randomization(enabled=False)))
    env.reset(seed=0)
    layer = env.layer
    dpos = {"left": np.array([0.01, -0.02, 0.005]), "right": np.array([-0.004, 0.0, 0.015])}
    drot = {"left": np.array([0.05, -0.1, 0.02]), "right": np.array([0.0, 0.03, -0.06])}
    closure = np.array([[0.3, 0.8]])
    target = np.zeros((1, 2, 7))
    for k, arm in enumerate(ARMS):
        dq, q = np.zeros(4), np.zeros(4)
        mujoco.mju_axisAngle2Quat(dq, drot[arm] / np.linalg.norm(drot[arm]), np.linalg.norm(drot[arm]))
        mujoco.mju_mulQuat(q, dq, layer.quat[arm])    # the rotation is in the world frame, applied on the left
        target[0, k] = [*(layer.pos[arm] + dpos[arm]), *q]
    action = pose_action(target, closure)
    assert action.shape == (1, ACTION_DIM) and action.dtype == np.float32
    np.testing.assert_allclose(action[0, [PER_ARM - 1, 2 * PER_ARM - 1]], closure[0], atol=1e-7)
    cmd = command_from_action(action[0].astype(np.float64), layer)
    assert cmd.shape == (2 * CMD_PER_ARM,)
    for k, arm in enumerate(ARMS):
        c = cmd[k * CMD_PER_ARM:(k + 1) * CMD_PER_ARM]
        np.testing.assert_allclose(c[:3], dpos[arm], atol=1e-6)     # float32 action: ~1e-7 m at 0.5 m
        np.testing.assert_allclose(c[3:6], drot[arm], atol=1e-5)
        assert c[6] == pytest.approx(closure[0, k], abs=1e-7)
    # applied, the command puts the layer's targets at the action's poses
    layer.command(cmd)
    for k, arm in enumerate(ARMS):
        np.testing.assert_allclose(layer.pos[arm], target[0, k, :3], atol=1e-6)
        assert abs(abs(float(np.dot(layer.quat[arm], target[0, k, 3:]))) - 1.0) < 1e-8
    # the action at the layer's own pose is the zero motion command
    here = pose_action(np.array([[[*layer.pos[a], *layer.quat[a]] for a in ARMS]]), np.zeros((1, 2)))
    np.testing.assert_allclose(command_from_action(here[0].astype(np.float64), layer), 0.0, atol=1e-5)
    env.close()


def test_relabel_goals_aims_lift_and_move_frames_where_the_target_comes_to_rest_and_keeps_the_rest():
    from types import SimpleNamespace

    from maptca.train.demos import relabel_goals

    steps = [SimpleNamespace(arm="left", pa=p) for p in ("grasp", "lift", "move", "release")] + \
            [SimpleNamespace(arm="right", pa=p) for p in ("grasp", "move")]
    # left: grasp on frames 0-1, lift 2-3, move 4-6, release 7, done 8; right: grasp 0-2, waits 3-4, move 5-8
    left = [0, 0, 1, 1, 2, 2, 2, 3, None]
    right = [4, 4, 4, None, None, 5, 5, 5, 5]
    T = len(left)
    progress = np.zeros((T, len(steps), 3))
    for t in range(T):
        for row in (left[t], right[t]):
            if row is not None:
                progress[t, row, 1] = 1.0
    action = np.arange(T * ACTION_DIM, dtype=np.float32).reshape(T, ACTION_DIM)
    # the left target pauses on frames 3 (the lift's end) and 7: the move latched on frame 6, a frame before
    # the hand came to rest; the right target never pauses (its last frame counts as one)
    action[:, :3] = np.array([0, 1, 2, 3, 3, 4, 5, 6, 6], np.float32)[:, None] / 100
    out = relabel_goals(action, progress, steps)
    pose_l, pose_r = slice(0, PER_ARM - 1), slice(PER_ARM, 2 * PER_ARM - 1)
    expected_left = [0, 1, 3, 3, 7, 7, 7, 7, 8]     # lift frames -> frame 3's target, move frames -> frame 7's
    expected_right = [0, 1, 2, 3, 4, 8, 8, 8, 8]
    for t in range(T):
        np.testing.assert_array_equal(out[t, pose_l], action[expected_left[t], pose_l])
        np.testing.assert_array_equal(out[t, pose_r], action[expected_right[t], pose_r])
    # closures are never relabelled, and nothing changes without goal PAs
    np.testing.assert_array_equal(out[:, [PER_ARM - 1, 2 * PER_ARM - 1]], action[:, [PER_ARM - 1, 2 * PER_ARM - 1]])
    np.testing.assert_array_equal(relabel_goals(action, progress, steps, goal_pas=(), pause_pas=()), action)


def test_relabel_goals_aims_a_tilts_frames_at_its_end_pose_orientation_included():
    from types import SimpleNamespace

    from maptca.train.demos import relabel_goals

    steps = [SimpleNamespace(arm="right", pa=p) for p in ("grasp", "tilt", "hold")]
    rows = [0, 0, 1, 1, 1, 2, 2]   # the right arm's active step per frame; the left arm has none
    T = len(rows)
    progress = np.zeros((T, len(steps), 3))
    progress[np.arange(T), rows, 1] = 1.0
    action = np.arange(T * ACTION_DIM, dtype=np.float32).reshape(T, ACTION_DIM) / 1000
    # the right target turns and rises during the tilt, and stops on frame 4, its last; the hold keeps still
    action[:, PER_ARM:PER_ARM + 3] = np.array([0, 0, 1, 2, 3, 3, 3], np.float32)[:, None] / 100
    out = relabel_goals(action, progress, steps)
    pose = slice(PER_ARM, 2 * PER_ARM - 1)   # position and both rotation columns
    for t in (2, 3, 4):
        np.testing.assert_array_equal(out[t, pose], action[4, pose])
    np.testing.assert_array_equal(out[[0, 1, 5, 6]], action[[0, 1, 5, 6]])   # grasp and hold keep their own
    np.testing.assert_array_equal(out[:, 2 * PER_ARM - 1], action[:, 2 * PER_ARM - 1])   # the closure too


def test_relabel_goals_aims_release_frames_at_the_bottom_pause_then_at_the_next_pause():
    from types import SimpleNamespace

    from maptca.train.demos import relabel_goals

    steps = [SimpleNamespace(arm="left", pa="release"), SimpleNamespace(arm="right", pa="hold")]
    # the demo's release: a pause above the bowl, lowering, a pause while the hand opens, rising
    z = np.array([0.90, 0.90, 0.85, 0.80, 0.80, 0.85])
    T = len(z)
    progress = np.zeros((T, 2, 3))
    progress[:, :, 1] = 1.0
    action = np.zeros((T, ACTION_DIM), np.float32)
    action[:, 2] = action[:, PER_ARM + 2] = z
    action[:, PER_ARM - 1] = np.linspace(1, 0, T)          # the closure opens
    out = relabel_goals(action, progress, steps)
    np.testing.assert_allclose(out[:, 2], z[[3, 3, 3, 3, 5, 5]])   # the pause above and the lowering aim at the
    #                                                               bottom pause, the rise at the last frame
    np.testing.assert_array_equal(out[:, PER_ARM - 1], action[:, PER_ARM - 1])   # closure kept
    np.testing.assert_array_equal(out[:, PER_ARM:], action[:, PER_ARM:])        # a hold keeps its path
    np.testing.assert_array_equal(relabel_goals(action, progress, steps, pause_pas=()), action)


def test_align_pushes_labels_every_demos_push_with_the_medoid_path_at_the_same_time_into_the_step():
    """Three demos push at different times and paces: after alignment each push frame holds the middle demo's
    path (the one nearest the others) at its time into the step, its last frame held; the other arm, the other
    frames and the input episodes are untouched; a demo without the push is refused."""
    from types import SimpleNamespace

    from maptca.sim.robot import ARMS
    from maptca.train.demos import DemoEpisode, align_pushes

    steps = [SimpleNamespace(arm="right", pa="release", key="right/release/obj_b"),
             SimpleNamespace(arm="right", pa="push", key="right/push/drawer")]
    right = ARMS.index("right")
    cols = slice(right * PER_ARM, (right + 1) * PER_ARM)

    def demo(start: int, length: int, scale: float, T: int = 12) -> DemoEpisode:
        progress = np.zeros((T, 2, 3))
        progress[:start, 0, 1] = 1.0
        progress[start:start + length, 1, 1] = 1.0
        action = np.zeros((T, ACTION_DIM), np.float32)
        action[:, :] = 7.0                                            # the left arm and the release frames
        action[start:start + length, cols] = scale * np.arange(1, length + 1, dtype=np.float32)[:, None]
        return DemoEpisode(va=np.zeros((T, 3)), progress=progress, r_now=np.zeros(T), action=action)

    demos = [demo(2, 4, 1.0), demo(3, 5, 1.1), demo(4, 6, 3.0)]   # the second lies between the other two
    before = [d.action.copy() for d in demos]
    out = align_pushes(demos, steps, [1])
    medoid = 1.1 * np.arange(1, 6, dtype=np.float32)
    for d, o, (start, length) in zip(demos, out, [(2, 4), (3, 5), (4, 6)]):
        expected = medoid[np.minimum(np.arange(length), 4)]        # the sixth frame holds the path's last
        np.testing.assert_allclose(o.action[start:start + length, cols], expected[:, None] * np.ones(PER_ARM))
        rest = np.ones(len(d.action), bool)
        rest[start:start + length] = False
        np.testing.assert_array_equal(o.action[rest], d.action[rest])
        np.testing.assert_array_equal(o.action[:, :right * PER_ARM], d.action[:, :right * PER_ARM])
    for d, b in zip(demos, before):
        np.testing.assert_array_equal(d.action, b)
    lacking = demo(2, 0, 1.0)
    with pytest.raises(ValueError, match="plan step 1 .right/push/drawer. is not active in every demo"):
        align_pushes([demos[0], lacking], steps, [1])
