"""Training the TCA policy on a real smoke LH_demo of lh1 (from the smoke DPA and a composer plan): BC and
DA-PPO resumed after an interruption equal the uninterrupted runs, a DA-PPO iteration learns (a critic warm-up
iteration trains the critic side only), the BC stage's MLflow run holds its metrics, tags and checkpoint and is
continued after an interruption, and a corrupted checkpoint fails naming its file."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import re
import shutil
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from maptca.train.bc import BCConfig, train_bc
from maptca.train.build import build_policy, embed_plan
from maptca.host import host_tags
from maptca.train import checkpoint
from maptca.train.checkpoint import CheckpointError, load_file, load_policy, resume_state, save_atomic, save_policy
from maptca.train.dappo import DAPPOConfig, train_dappo
from maptca.train.demos import load_lh_demo, split_episodes, to_samples

SIZES = {"window": 2, "d_model": 32, "n_heads": 4}   # the smoke preset's


class Interrupt(Exception):
    """Raised from a training callback: the process died after that epoch's (iteration's) checkpoint."""


def _interrupt_after(n: int):
    def callback(i: int) -> None:
        if i == n:
            raise Interrupt(i)
    return callback


@pytest.fixture(autouse=True)
def _keep_torch_threads():
    """The trainers set the process-wide torch thread count; put it back for the other tests."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def lh1(task_data):
    """A real smoke LH_demo dataset of lh1 (two successful synthesized demos of a composer plan), its plan,
    and a freshly built policy."""
    return task_data("lh1", SIZES)


def _assert_same_state(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k].float(), b[k].float(), atol=1e-6, rtol=0), k


# --- what the policy reads ---------------------------------------------------------------------------------------
def test_a_spheres_orientation_is_left_out_of_the_va_frame_offline_and_online(lh1):
    """lh1's apple and orange are spheres: the demos' frames and the live env's both carry the identity quaternion
    for them whatever the bodies' real orientation, and the same positions; other shapes keep theirs."""
    from maptca.policy.features import VAFeatures, unoriented_bodies
    from maptca.policy.runtime import PolicyEnv

    identity = np.array([1.0, 0.0, 0.0, 0.0], np.float32)
    quats = [slice(7 * b + 3, 7 * b + 7) for b in (0, 1)]
    for e in lh1.episodes:
        for q in quats:
            np.testing.assert_array_equal(e.va[:, q], np.broadcast_to(identity, (len(e.va), 4)))
    env = PolicyEnv(lh1.spec)
    try:
        obs, _ = env.reset(seed=3)
        real = env.env._obs()["environment_state"]
        assert not np.allclose(real[quats[0]], identity)   # the scene turned the apple at reset
        for q in quats:
            np.testing.assert_array_equal(obs["va"][q], identity)
        np.testing.assert_allclose(obs["va"][:3], real[:3], rtol=1e-6)   # its position is still observed
    finally:
        env.close()
    # the seen task's policy on unseen objects (ellipsoids) reads the frame it was trained on (spheres: none)
    unseen = dataclasses.replace(lh1.spec, objects=("strawberry", "lemon"))
    for spec, oriented in ((unseen, True), (dataclasses.replace(unseen, trained_objects=("apple", "orange")), False)):
        env = PolicyEnv(spec)
        try:
            obs, _ = env.reset(seed=3)
            assert np.allclose(obs["va"][quats[0]], env.env._obs()["environment_state"][quats[0]]) == oriented
            assert np.array_equal(obs["va"][quats[0]], identity) != oriented
        finally:
            env.close()
    assert unoriented_bodies(("obj_a", "obj_b", "drawer"), ("box", "soap")) == ()
    assert unoriented_bodies(("obj_a", "obj_b", "tray"), ("peach", "pear")) == (0,)
    pose = np.arange(14, dtype=float)
    np.testing.assert_array_equal(VAFeatures("lh2", 2, 100).frame(np.zeros(88), pose, 0, np.zeros(2))[:14], pose)
    with pytest.raises(ValueError, match="unoriented bodies must be in"):
        VAFeatures("lh1", 2, 100, unoriented=(2,))


def test_the_va_frame_holds_a_hand_only_while_its_arm_is_on_a_push():
    """With push rows, the frame ends with each arm's grasp-site position (forward kinematics of its joints) while
    that arm's push step is active, zeros otherwise; the rest of the frame is the frame without them."""
    from maptca.policy.features import VAFeatures, push_rows
    from maptca.sim.ik import ArmIK
    from maptca.sim.plans import reference_plan
    from maptca.sim.robot import ARMS, HOME_ARM, arm_slice
    from maptca.sim.scene import compile_scene

    plan = reference_plan("lh2")
    rows = push_rows(plan)
    right = ARMS.index("right")
    assert rows[right] == [i for i, s in enumerate(plan) if s.pa == "push"] and rows[right] and not rows[1 - right]
    va, plain = VAFeatures("lh2", 3, 100, push_rows=rows), VAFeatures("lh2", 3, 100)
    assert va.dim == plain.dim + 6
    state = np.zeros(88)
    for arm in ARMS:
        state[arm_slice(arm)] = HOME_ARM[arm]
    pose, clock = np.arange(21, dtype=float), np.zeros(2)
    progress = np.zeros((len(plan), 3))
    progress[0, 1] = 1.0                     # the first step active: no push
    f = va.frame(state, pose, 5, clock, progress)
    np.testing.assert_array_equal(f[:plain.dim], plain.frame(state, pose, 5, clock))
    np.testing.assert_array_equal(f[plain.dim:], np.zeros(6))
    progress[rows[right][0], 1] = 1.0        # the right arm pushing
    f = va.frame(state, pose, 5, clock, progress)
    hand = ArmIK(compile_scene("lh2"), "right").forward(HOME_ARM["right"])[0]
    np.testing.assert_allclose(f[plain.dim + 3 * right:plain.dim + 3 * right + 3], hand, atol=1e-6)
    np.testing.assert_array_equal(f[plain.dim + 3 * (1 - right):plain.dim + 3 * (1 - right) + 3], np.zeros(3))
    with pytest.raises(ValueError, match="progress is required with push_rows"):
        va.frame(state, pose, 5, clock)
    with pytest.raises(ValueError, match="push_rows must hold one list of plan rows per arm"):
        VAFeatures("lh2", 3, 100, push_rows=[[8]])


def test_the_va_frame_holds_a_hands_closure_only_while_its_arm_releases():
    """With release rows, each arm's hand closure (0 at HAND_OPEN, 1 at HAND_CLOSED) while that arm's release is
    active, zeros otherwise, before the pushing hands (which a push expert's ensemble cuts off the end)."""
    from maptca.policy.features import VAFeatures, gentle_release_rows, push_rows
    from maptca.sim.plans import reference_plan
    from maptca.sim.robot import ARMS, HAND_CLOSED, HAND_OPEN, hand_closure, hand_slice

    assert hand_closure(HAND_OPEN) == pytest.approx(0.0) and hand_closure(HAND_CLOSED) == pytest.approx(1.0)
    assert hand_closure((HAND_OPEN + 2 * HAND_CLOSED) / 3) == pytest.approx(2 / 3)
    plan = reference_plan("lh4")
    rows = gentle_release_rows(plan)
    assert [[plan[i].key for i in r] for r in rows] == [["left/release/obj_a"], ["right/release/obj_b"]]
    assert gentle_release_rows(reference_plan("lh1")) == [[], []]   # into a bowl: let go where the hand is
    assert gentle_release_rows(plan, ("drawer",)) == [[], []] and gentle_release_rows(plan, ("tray",)) == rows
    va = VAFeatures("lh4", 3, 100, release_rows=rows, push_rows=push_rows(plan))
    plain, pushing = VAFeatures("lh4", 3, 100), VAFeatures("lh4", 3, 100, push_rows=push_rows(plan))
    assert va.dim == plain.dim + 8 == pushing.dim + 2 and va.physical_mask()[plain.dim:plain.dim + 2].all()
    state = np.zeros(88)
    state[hand_slice("left")] = HAND_CLOSED
    state[hand_slice("right")] = (HAND_OPEN + HAND_CLOSED) / 2
    pose, clock = np.arange(21, dtype=float), np.zeros(2)
    progress = np.zeros((len(plan), 3))
    progress[0, 1] = progress[4, 1] = 1.0    # both arms grasping: no release
    f = va.frame(state, pose, 5, clock, progress)
    np.testing.assert_array_equal(f[:plain.dim], plain.frame(state, pose, 5, clock))
    np.testing.assert_array_equal(f[plain.dim:plain.dim + 2], np.zeros(2))
    progress[4, 1], progress[rows[1][0], 1] = 0.0, 1.0   # the right arm releases, the left still grasps
    f = va.frame(state, pose, 5, clock, progress)
    np.testing.assert_allclose(f[plain.dim:plain.dim + 2], [0.0, 0.5], atol=1e-6)
    np.testing.assert_array_equal(f[plain.dim + 2:], pushing.frame(state, pose, 5, clock, progress)[plain.dim:])
    progress[0, 1], progress[rows[0][0], 1] = 0.0, 1.0   # and the left
    assert va.frame(state, pose, 5, clock, progress)[plain.dim + ARMS.index("left")] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="progress is required with release_rows"):
        va.frame(state, pose, 5, clock)
    with pytest.raises(ValueError, match="release_rows must hold one list of plan rows per arm"):
        VAFeatures("lh4", 3, 100, release_rows=[[7]])


def test_the_policy_env_and_the_demos_show_the_releasing_hand_alike(task_data):
    """A policy env with release_hands frames its observation as load_lh_demo frames the demos with it: two entries
    more, zero until an arm releases; in the demos (lh2's, into the drawer) each arm's entry rises from zero when
    its release begins (the hand still closed on the object) and falls as the hand opens."""
    from maptca.policy.features import gentle_release_rows
    from maptca.policy.runtime import PolicyEnv
    from maptca.train.demos import load_lh_demo

    d = task_data("lh2", SIZES, scripted=True).data
    spec = d.env_spec(16)
    plain, env = PolicyEnv(spec), PolicyEnv(dataclasses.replace(spec, release_hands=("drawer",)))
    episodes = load_lh_demo(d.lh_demo_root, d.task, d.horizon, d.pa_steps, release_hands=("drawer",))
    try:
        obs, _ = env.reset(seed=1)
        F = plain.observation_space["va"].shape[0]
        assert obs["va"].shape == (F + 2,) == episodes[0].va.shape[1:]
        np.testing.assert_array_equal(obs["va"][F:], np.zeros(2))
    finally:
        env.close()
        plain.close()
    for e in episodes:
        for k, rows in enumerate(gentle_release_rows(d.pa_steps)):
            on = e.progress[:, rows[0], 1] > 0.5
            closure = e.va[:, F + k]
            assert on.any() and np.all(closure[~on] == 0.0)
            assert closure[on][0] > 0.6 and closure[on].min() < closure[on][0] - 0.05
    # the tray's releases alone: lh2 has none, so both entries stay zero (`run_bc_stage` names only the
    # containers a plan releases into)
    for e in load_lh_demo(d.lh_demo_root, d.task, d.horizon, d.pa_steps, release_hands=("tray",)):
        assert e.va.shape[1] == F + 2 and np.all(e.va[:, F:] == 0.0)


def test_the_policy_env_shows_the_pushing_hand_once_its_push_is_the_arms_step():
    """lh2's policy env with push_hands: zeros in the hands' place while the right arm is on its grasp, its grasp
    site (the oracle's ``hands``) once every step before its drawer push has latched."""
    from maptca.baselines.handwritten import hand_written_reply
    from maptca.policy.runtime import PolicyEnv, PolicyEnvSpec

    spec = PolicyEnvSpec("lh2", (), hand_written_reply("lh2").model_dump_json(), 100, 16)
    plain, env = PolicyEnv(spec), PolicyEnv(dataclasses.replace(spec, push_hands=True))
    try:
        obs, _ = env.reset(seed=1)
        F = plain.observation_space["va"].shape[0]
        assert obs["va"].shape == (F + 6,) and env.observation_space["va"].shape == (F + 6,)
        np.testing.assert_array_equal(obs["va"][F:], np.zeros(6))
        push = next(s.key for s in env.env.plan if s.pa == "push")
        env.env.pa_done.update({k: True for k in env.env.pa_done if k != push})
        obs = env._observe(env.env._obs())
        np.testing.assert_allclose(obs["va"][F + 3:], obs["hands"][1], atol=1e-5)   # the right arm pushes
        np.testing.assert_array_equal(obs["va"][F:F + 3], np.zeros(3))
        assert obs["progress"][[s.key for s in env.env.plan].index(push), 1] == 1.0
    finally:
        env.close()
        plain.close()


def test_the_va_frame_hides_what_a_free_push_moves_only_while_it_pushes():
    """With hidden bodies, the poses of the pushed body and of what the plan released into it are NaN (not
    observed) while the push row is active; the other bodies, and every body before the push, are
    as measured. lh3's cup push is not free (the arm holds the cup): nothing to hide there."""
    from maptca.policy.features import VAFeatures, pushed_bodies
    from maptca.sim.plans import reference_plan

    plan = reference_plan("lh2")
    push = next(i for i, s in enumerate(plan) if s.pa == "push")
    assert pushed_bodies(plan, ("obj_a", "obj_b", "drawer")) == {push: [0, 1, 2]}
    assert pushed_bodies(plan, ("drawer", "obj_b")) == {push: [0, 1]}   # only the bodies the VA observes
    assert pushed_bodies(reference_plan("lh4"), ("obj_a", "obj_b", "tray")) == {8: [0, 1, 2]}
    assert pushed_bodies(reference_plan("lh3"), ("cup", "kettle")) == {}
    va, plain = VAFeatures("lh2", 3, 100, hidden={push: [0, 2]}), VAFeatures("lh2", 3, 100)
    assert va.dim == plain.dim + 1                               # the push row's hidden flag
    assert va.physical_mask().tolist() == plain.physical_mask().tolist() + [0.0]
    pose, clock, state = np.arange(21, dtype=float) + 1.0, np.zeros(2), np.zeros(88)
    progress = np.zeros((len(plan), 3))
    progress[push - 1, 1] = 1.0              # the release before the push: nothing hidden, the flag down
    np.testing.assert_array_equal(va.frame(state, pose, 5, clock, progress),
                                  np.r_[plain.frame(state, pose, 5, clock), 0.0])
    progress[push - 1, 1], progress[push, 1] = 0.0, 1.0
    f, seen = va.frame(state, pose, 5, clock, progress), plain.frame(state, pose, 5, clock)
    assert np.isnan(f[0:7]).all() and np.isnan(f[14:21]).all() and f[-1] == 1.0
    np.testing.assert_array_equal(f[7:14], pose[7:14])          # the body the push does not move
    np.testing.assert_array_equal(f[21:-1], seen[21:])          # the time and the clocks
    np.testing.assert_array_equal(pose, np.arange(21) + 1.0)    # the caller's array is not written
    with pytest.raises(ValueError, match="progress is required with hidden bodies"):
        va.frame(state, pose, 5, clock)
    with pytest.raises(ValueError, match="hidden bodies must be in"):
        VAFeatures("lh2", 3, 100, hidden={push: [3]})


def test_the_policy_env_hides_the_drawer_once_its_push_is_the_arms_step():
    """lh2's policy env with hide_pushed: the drawer's and the items' poses as simulated until the push is the
    right arm's step, then hidden (NaN) and flagged (the frame's last entry, one more than the plain env's)."""
    from maptca.baselines.handwritten import hand_written_reply
    from maptca.policy.runtime import PolicyEnv, PolicyEnvSpec

    spec = PolicyEnvSpec("lh2", (), hand_written_reply("lh2").model_dump_json(), 100, 16)
    plain, env = PolicyEnv(spec), PolicyEnv(dataclasses.replace(spec, hide_pushed=True))
    try:
        obs, _ = env.reset(seed=1)
        poses = env.env._obs()["environment_state"]
        assert obs["va"].shape[0] == plain.observation_space["va"].shape[0] + 1 and obs["va"][-1] == 0.0
        np.testing.assert_allclose(obs["va"][:len(poses)], poses, atol=1e-6)
        push = next(s.key for s in env.env.plan if s.pa == "push")
        env.env.pa_done.update({k: True for k in env.env.pa_done if k != push})
        obs = env._observe(env.env._obs())
        assert np.isnan(obs["va"][:len(poses)]).all() and np.isfinite(obs["va"][len(poses):]).all()
        assert obs["va"][-1] == 1.0
    finally:
        env.close()
        plain.close()


# --- BC ---------------------------------------------------------------------------------------------------------
def test_build_policy_draws_the_same_initial_weights_from_the_same_seed_and_leaves_the_global_generator(lh1):
    emb = embed_plan(lh1.data.reply, lh1.data.objects, lh1.embedder)
    state = torch.random.get_rng_state()
    a = build_policy(lh1.episodes, lh1.data.reply, emb, SIZES, seed=3).state_dict()
    assert torch.equal(torch.random.get_rng_state(), state)   # the caller's random stream is not consumed
    torch.rand(7)   # a moved global generator must not matter
    b = build_policy(lh1.episodes, lh1.data.reply, emb, SIZES, seed=3).state_dict()
    c = build_policy(lh1.episodes, lh1.data.reply, emb, SIZES, seed=4).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a if a[k].is_floating_point())


def test_a_training_state_written_on_another_machine_resumes_with_a_warning_naming_what_differs(
        tmp_path, monkeypatch, caplog):
    """The work is kept, but the user is told the run no longer equals an uninterrupted one (`maptca.host`)."""
    path = save_atomic(checkpoint.training_state("run-a", epoch=2), tmp_path / "state.pt")
    with caplog.at_level("WARNING", logger=checkpoint.__name__):
        assert resume_state(path, "run-a")["epoch"] == 2
    assert not caplog.records   # the same machine: silent
    monkeypatch.setattr(checkpoint, "host_tags", lambda: {**host_tags(), "host/torch_cpu_capability": "OTHER"})
    with caplog.at_level("WARNING", logger=checkpoint.__name__):
        assert resume_state(path, "run-a")["epoch"] == 2
    (record,) = caplog.records
    assert "another machine" in record.getMessage() and "'OTHER' here" in record.getMessage()
    assert f"{host_tags()['host/torch_cpu_capability']!r} there" in record.getMessage()


@pytest.mark.parametrize("ema_decay", [0.0, 0.9])
def test_bc_resumed_after_an_interruption_equals_the_uninterrupted_run(lh1, tmp_path, ema_decay):
    assert len(lh1.episodes) == 2 and lh1.policy.plan_steps == len(lh1.data.reply.steps)
    # BC's input noise perturbs the measured poses, not the time and the phase clocks (the last 3 of lh1's 17)
    assert lh1.policy.va_noise_mask.tolist() == [1.0] * 14 + [0.0] * 3
    W, S = lh1.policy.config.window, lh1.policy.config.max_plan_steps
    train, val = to_samples(lh1.episodes[:1], W, S), to_samples(lh1.episodes[1:], W, S)
    # obs noise on: the resumed run must also continue the random generator
    cfg = BCConfig(epochs=3, batch_size=64, obs_noise=0.2, threads=1, ema_decay=ema_decay)

    full = copy.deepcopy(lh1.policy)
    ref = train_bc(full, train, val, cfg, tmp_path / "full.pt", "run-a")

    part = copy.deepcopy(lh1.policy)
    with pytest.raises(Interrupt):
        train_bc(part, train, val, cfg, tmp_path / "part.pt", "run-a", on_epoch_end=_interrupt_after(1))
    assert resume_state(tmp_path / "part.pt", "run-a")["epoch"] == 1
    assert resume_state(tmp_path / "part.pt", "run-a")["host"] == host_tags()   # the machine that wrote it
    assert resume_state(tmp_path / "part.pt", "another-run") is None   # another run's key never resumes it
    resumed = copy.deepcopy(lh1.policy)   # as a restarted process would: fresh weights, the state from the file
    seen = []
    res = train_bc(resumed, train, val, cfg, tmp_path / "part.pt", "run-a", on_epoch_end=seen.append)

    assert res.resumed_from_epoch == 1 and seen == [2, 3]
    assert res.history == ref.history and len(res.history) == 3
    assert ref.final["losses/bc_train_loss"] < ref.history[0]["initial_train_loss"]
    assert np.isfinite(ref.final["losses/bc_val_loss"])
    _assert_same_state(resumed.state_dict(), full.state_dict())
    # and the weights did move
    assert any(not torch.equal(v, lh1.policy.state_dict()[k]) for k, v in full.state_dict().items())


def test_bc_keeps_the_moving_average_of_its_weights(lh1, tmp_path, monkeypatch):
    """With `ema_decay` the kept policy is the average of the weights after each step, w_ema <- d w_ema + (1 - d) w
    (the first step's weights to begin with), recomputed here step by step from a run that stops after each."""
    W, S = lh1.policy.config.window, lh1.policy.config.max_plan_steps
    train = to_samples(lh1.episodes, W, S)
    steps_per_epoch = math.ceil(len(train) / 256)
    cfg = BCConfig(epochs=2, batch_size=256, obs_noise=0.0, threads=1, ema_decay=0.8)
    averaged = copy.deepcopy(lh1.policy)
    train_bc(averaged, train, train.take(slice(0, 0)), cfg, tmp_path / "ema.pt", "ema")
    # the same run without the average, its weights taken after every optimizer step
    plain = copy.deepcopy(lh1.policy)
    seen = []
    real_step = torch.optim.AdamW.step

    def step_and_keep(self, *a, **k):
        out = real_step(self, *a, **k)
        seen.append({n: p.detach().clone() for n, p in plain.named_parameters()})
        return out

    monkeypatch.setattr(torch.optim.AdamW, "step", step_and_keep)
    train_bc(plain, train, train.take(slice(0, 0)), dataclasses.replace(cfg, ema_decay=0.0), tmp_path / "p.pt", "p")
    monkeypatch.undo()
    assert len(seen) == 2 * steps_per_epoch >= 2
    expect = dict(seen[0])
    for w in seen[1:]:
        expect = {n: 0.8 * expect[n] + 0.2 * w[n] for n in expect}
    got = dict(averaged.named_parameters())
    for n, v in expect.items():
        if n != "log_std":   # set from the residuals afterwards, in both runs
            torch.testing.assert_close(got[n].detach(), v, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(got["head.1.bias"], dict(plain.named_parameters())["head.1.bias"])


# --- DA-PPO -----------------------------------------------------------------------------------------------------
# the first of the two iterations updates the critic only (BC leaves it untrained), the second everything
PPO = DAPPOConfig(iterations=2, num_envs=2, num_workers=2, rollout_steps=24, minibatch_size=24, update_epochs=2,
                  demo_batch=64, critic_warmup=1, threads=1)
FIXED_BUFFERS = ("va_mean", "va_std", "va_noise_mask", "action_mean", "action_std", "plan_static", "plan_pad",
                 "demo_static", "demo_reward")
ACTOR = ("head.", "decoder.", "pa.", "log_std")   # what only the policy's losses (clip, demo) train
CRITIC = ("lh.critic.", "lh.embed.", "lh.attn.", "lh.norm.")   # the value head and the LH encoder it reads


def _changed(before: dict, after: dict) -> list[str]:
    return [k for k in before if not torch.equal(before[k], after[k])]


@pytest.fixture(scope="module")
def dappo_runs(lh1, tmp_path_factory):
    """Two DA-PPO iterations uninterrupted (with the weights after the first kept), and the same run
    interrupted after its first iteration and resumed."""
    tmp = tmp_path_factory.mktemp("dappo")
    threads = torch.get_num_threads()
    try:
        full = copy.deepcopy(lh1.policy)
        after_first = {}

        def keep(i):
            if i == 1:
                after_first.update({k: v.clone() for k, v in full.state_dict().items()})

        ref = train_dappo(full, lh1.spec, lh1.samples, PPO, tmp / "full.pt", "ppo-a", on_iteration_end=keep)
        part = copy.deepcopy(lh1.policy)
        with pytest.raises(Interrupt):
            train_dappo(part, lh1.spec, lh1.samples, PPO, tmp / "part.pt", "ppo-a",
                        on_iteration_end=_interrupt_after(1))
        resumed = copy.deepcopy(lh1.policy)
        res = train_dappo(resumed, lh1.spec, lh1.samples, PPO, tmp / "part.pt", "ppo-a")
    finally:
        torch.set_num_threads(threads)
    return SimpleNamespace(full=full, ref=ref, after_first=after_first, resumed=resumed, res=res)


def test_one_dappo_iteration_changes_the_weights(lh1, tmp_path):
    cfg = dataclasses.replace(PPO, iterations=1, critic_warmup=0, num_workers=1)
    policy = copy.deepcopy(lh1.policy)
    result = train_dappo(policy, lh1.spec, lh1.samples, cfg, tmp_path / "state.pt", "one")
    changed = _changed(lh1.policy.state_dict(), policy.state_dict())
    for group in ACTOR + CRITIC:
        assert any(k.startswith(group) for k in changed), (group, changed)
    assert not set(FIXED_BUFFERS) & set(changed), changed   # the task's context is fixed
    (row,) = result.history
    assert row["iteration"] == 1 and row["global_step"] == result.global_step == cfg.num_envs * cfg.rollout_steps
    for k in ("losses/policy_loss", "losses/value_loss", "losses/demo_loss", "losses/approx_kl", "charts/SPS"):
        assert np.isfinite(row[k]), (k, row[k])
    assert row["losses/demo_loss"] > 0 and row["charts/demo_lambda"] == cfg.demo_lambda
    assert resume_state(tmp_path / "state.pt", "one")["iteration"] == 1


def test_critic_warmup_iteration_trains_the_critic_only(lh1, dappo_runs):
    before, first, last = lh1.policy.state_dict(), dappo_runs.after_first, dappo_runs.full.state_dict()
    # the exploration std starts at BC's times explore_std_scale, and the warm-up leaves it there
    torch.testing.assert_close(first["log_std"], before["log_std"] + math.log(PPO.explore_std_scale))
    warm = [k for k in _changed(before, first) if k != "log_std"]
    assert all(k.startswith(CRITIC) for k in warm) and any(k.startswith("lh.critic.") for k in warm), \
        [k for k in warm if not k.startswith(CRITIC)]
    full = _changed(first, last)
    for group in ACTOR + CRITIC:
        assert any(k.startswith(group) for k in full), (group, full)
    assert not set(FIXED_BUFFERS) & set(full), full
    h = dappo_runs.ref.history
    assert [r["global_step"] for r in h] == [48, 96]
    # lambda is 0 while only the critic learns, then starts its decay at the first actor update
    assert h[0]["charts/demo_lambda"] == 0.0 and "losses/demo_loss" not in h[0]
    assert h[1]["charts/demo_lambda"] == pytest.approx(PPO.demo_lambda)


def test_dappo_resumed_after_an_interruption_equals_the_uninterrupted_run(dappo_runs):
    ref, res = dappo_runs.ref, dappo_runs.res
    assert res.resumed_from_iteration == 1
    assert res.global_step == ref.global_step == PPO.iterations * PPO.num_envs * PPO.rollout_steps
    timing = ("charts/SPS", "charts/rollout_SPS")   # wall-clock rates: the only fields that may differ
    strip = lambda h: [{k: v for k, v in r.items() if k not in timing} for r in h]  # noqa: E731
    assert strip(res.history) == strip(ref.history) and len(res.history) == 2
    _assert_same_state(dappo_runs.resumed.state_dict(), dappo_runs.full.state_dict())


def test_a_stage_reuses_its_trainings_only_for_the_same_code(lh1, dagger_runs, tmp_path):
    """A rerun of a stage with the code unchanged reuses its finished training; the asset's code version is in
    the run keys, so a training by other code (a changed loss, say) is not taken for this code's."""
    from maptca.tracking import Tracker
    from maptca.train.checkpoint import save_policy
    from maptca.train.bc_stage import run_bc_stage
    from maptca.train.dappo_stage import run_dappo_stage
    from maptca.train.stages import POLICY_FILE, CheckpointEval

    tracker = Tracker(tmp_path / "mlflow", "maptca/lh1")
    check = CheckpointEval(1, 20_000, num_envs=1, num_workers=1)
    cfg = BCConfig(epochs=2, batch_size=128, threads=1)

    def bc(code_version: str) -> list[int]:
        trained: list[int] = []
        run_bc_stage(lh1.data, SIZES, cfg, 0.5, tmp_path / "bc_out", tmp_path / "bc_work", tracker, {}, check,
                     lh1.embedder, on_epoch_end=trained.append, code_version=code_version)
        return trained

    assert bc("code-a") == [1, 2]
    assert bc("code-a") == []          # reused: nothing trained
    assert bc("code-b") == [1, 2]      # other code: trained again
    bc_dir = tmp_path / "bc"
    save_policy(dagger_runs.full, bc_dir / POLICY_FILE, {"partition": "lh1", "horizon": lh1.data.horizon,
                                                         "method": "bc"})
    ppo = dataclasses.replace(PPO, iterations=1, critic_warmup=0, num_workers=1)

    def dappo(code_version: str) -> list[int]:
        trained: list[int] = []
        run_dappo_stage(lh1.data, bc_dir, ppo, tmp_path / "ppo_out", tmp_path / "ppo_work", tracker, {}, check,
                        on_iteration_end=trained.append, code_version=code_version)
        return trained

    assert dappo("code-a") == [1]
    assert dappo("code-a") == []
    assert dappo("code-b") == [1]

# --- the BC stage's MLflow run ----------------------------------------------------------------------------------
def test_bc_stage_mlflow_run_has_metrics_tags_and_checkpoint(lh1, tmp_path):
    from dagster import AssetKey
    from mlflow.tracking import MlflowClient

    from assets_defs.training import BC_CODE_VERSION, training_tags
    from maptca.tracking import Tracker
    from maptca.train.bc_stage import run_bc_stage
    from maptca.train.stages import METRICS_FILE, POLICY_FILE, CheckpointEval

    context = SimpleNamespace(run=SimpleNamespace(run_id="dagster-run-1"), asset_key=AssetKey("bc_checkpoint"),
                              partition_key="lh1")
    tags = training_tags(context, "MAP-TCA/bc", BC_CODE_VERSION)
    tracker = Tracker(tmp_path / "mlflow", "maptca/lh1")
    cfg = BCConfig(epochs=3, batch_size=128, threads=1)
    out, work = tmp_path / "bc_checkpoint" / "lh1", tmp_path / "work"
    args = (lh1.data, SIZES, cfg, 0.5, out, work, tracker, tags, CheckpointEval(1, 10_000, num_envs=1), lh1.embedder)

    # interrupted after epoch 2, then run again: one MLflow run, continued, with no gaps or duplicate steps
    with pytest.raises(Interrupt):
        run_bc_stage(*args, on_epoch_end=_interrupt_after(2))
    summary = run_bc_stage(*args)

    client = MlflowClient(tracking_uri=tracker.uri)
    run = client.get_run(summary["mlflow_run_id"])
    assert run.info.status == "FINISHED"
    exp = client.get_experiment_by_name("maptca/lh1")
    assert [r.info.run_id for r in client.search_runs([exp.experiment_id])] == [run.info.run_id]
    history = client.get_metric_history(run.info.run_id, "losses/bc_train_loss")
    assert sorted(m.step for m in history) == [1, 2, 3]
    assert [m.value for m in sorted(history, key=lambda m: m.step)] == pytest.approx(
        [r["losses/bc_train_loss"] for r in summary["history"]])
    assert len(client.get_metric_history(run.info.run_id, "losses/bc_val_loss")) == cfg.epochs
    assert "eval/average_pa_success" in run.data.metrics
    for k in ("dagster_run_id", "asset", "partition", "method", "code_version"):
        assert k in run.data.tags, k
    assert run.data.tags["dagster_run_id"] == "dagster-run-1" and run.data.tags["asset"] == "bc_checkpoint"
    assert run.data.tags["partition"] == "lh1" and run.data.tags["code_version"] == BC_CODE_VERSION
    # the machine, in the run and in the summary (a seed fixes a training on one kind of CPU only)
    assert summary["host"]["host/torch_cpu_capability"] == run.data.tags["host/torch_cpu_capability"] != ""
    assert run.data.params["epochs"] == "3" and run.data.params["tca.window"] == "2"
    assert [a.path for a in client.list_artifacts(run.info.run_id, "checkpoint")] == ["checkpoint/policy.pt"]
    assert "plots/curves.png" in [a.path for a in client.list_artifacts(run.info.run_id, "plots")]
    # the artifacts live under the tracker's root, not in ./mlruns
    assert list((tmp_path / "mlflow" / "artifacts").rglob("policy.pt"))

    policy, meta = load_policy(out / POLICY_FILE)
    assert meta["horizon"] == lh1.data.horizon and meta["method"] == "bc"
    assert (out / METRICS_FILE).exists() and summary["final"]["epoch"] == 3
    va, prog, r_now = lh1.samples.va[:4], lh1.samples.progress[:4], lh1.samples.r_now[:4]
    assert policy(va, prog, r_now)[0].shape == (4, 20)


# --- checkpoint files -------------------------------------------------------------------------------------------
def test_corrupted_checkpoint_raises_checkpoint_error_naming_the_file(lh1, tmp_path):
    bad = tmp_path / "training_state.pt"
    bad.write_bytes(b"\x00not a torch file at all")
    with pytest.raises(CheckpointError, match="training_state.pt"):
        load_file(bad)
    # a truncated (half-written) file likewise, and the trainer reports it rather than silently starting over
    good = save_policy(lh1.policy, tmp_path / "policy.pt", {"horizon": 1})
    data = good.read_bytes()
    (tmp_path / "half.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"half\.pt.*corrupted or truncated"):
        load_policy(tmp_path / "half.pt")
    with pytest.raises(CheckpointError, match="training_state.pt"):
        train_bc(copy.deepcopy(lh1.policy), lh1.samples, lh1.samples.take(slice(0, 0)), BCConfig(epochs=1), bad, "k")
    # a readable file that is not a policy
    save_atomic({"run_key": "x"}, tmp_path / "state.pt")
    with pytest.raises(CheckpointError, match=r"state\.pt.*not a TCA policy file"):
        load_policy(tmp_path / "state.pt")
    assert not list(tmp_path.glob(".*.tmp-*"))   # atomic writes leave no temp files
    policy, meta = load_policy(good)
    _assert_same_state(policy.state_dict(), lh1.policy.state_dict())
    assert meta == {"horizon": 1}


# --- the evaluation cache ---------------------------------------------------------------------------------------
def test_evaluation_cache_returns_the_kept_result_and_misses_on_other_weights_or_seeds(lh1, tmp_path):
    import json

    from maptca.eval.rollout import evaluate_policy

    cache, seeds = tmp_path / "eval_cache", [10_000, 10_001]
    policy = copy.deepcopy(lh1.policy)
    first = evaluate_policy(policy, lh1.spec, seeds, num_envs=2, num_workers=0, progress=False, cache_dir=cache)
    (kept,) = cache.glob("*.json")
    # mark the kept result: a second evaluation that returns the mark read it instead of running the episodes
    blob = json.loads(kept.read_text())
    kept.write_text(json.dumps({**blob, "returns": [-123.0, -456.0]}))
    # a reloaded copy of the same weights is the same policy to the cache
    reloaded, _ = load_policy(save_policy(policy, tmp_path / "policy.pt", {"horizon": 1}))
    again = evaluate_policy(reloaded, lh1.spec, seeds, num_envs=2, num_workers=0, progress=False, cache_dir=cache)
    assert again.returns.tolist() == [-123.0, -456.0]
    assert again.done.tolist() == first.done.tolist() and again.plan_keys == first.plan_keys
    # other seeds, or other weights: evaluated (the mark is not returned) and kept beside the first
    other = evaluate_policy(policy, lh1.spec, seeds[:1], num_envs=1, num_workers=0, progress=False, cache_dir=cache)
    assert other.returns[0] == pytest.approx(first.returns[0])
    with torch.no_grad():
        policy.head[1].bias.add_(0.5)
    moved = evaluate_policy(policy, lh1.spec, seeds, num_envs=2, num_workers=0, progress=False, cache_dir=cache)
    assert moved.returns.tolist() != [-123.0, -456.0]
    assert len(list(cache.glob("*.json"))) == 3
    # a damaged kept file is evaluated again and replaced, not trusted
    kept.write_text("{not json")
    redone = evaluate_policy(reloaded, lh1.spec, seeds, num_envs=2, num_workers=0, progress=False, cache_dir=cache)
    assert redone.returns.tolist() == pytest.approx(first.returns.tolist())
    assert json.loads(kept.read_text())["returns"] == pytest.approx(first.returns.tolist())


def test_the_evaluation_cache_keys_on_the_code_an_evaluation_runs_and_not_on_the_rest():
    from maptca.eval.cache import EVALUATION_MODULES
    from maptca.sources import module_closure

    code = module_closure(*EVALUATION_MODULES)
    assert {"maptca.eval.rollout", "maptca.policy.inference", "maptca.sim.env", "maptca.sim.task_space",
            "maptca.sim.vector", "maptca.planner.reward"} <= code
    # the training, the planner and the reports: a change there keeps the evaluations of unchanged weights
    assert not code & {"maptca.train.bc", "maptca.train.dagger", "maptca.train.dappo", "maptca.train.stages",
                       "maptca.planner.planner", "maptca.eval.report"}

def test_eval_report_reads_the_training_checks_evaluation_from_the_cache(lh1, tmp_path):
    """The training check leaves the spec's defaults unset and eval_report fills them from the checkpoint's
    meta (`trained_objects`): one env, so one key; other trained objects are another frame, another key."""
    import json

    from maptca.eval.cache import evaluation_key
    from maptca.eval.compare import MethodCheckpoint, evaluate_method
    from maptca.sim.tasks import TASKS, variant
    from maptca.train.stages import CheckpointEval

    cache, seeds = tmp_path / "eval_cache", [20_000, 20_001]
    CheckpointEval(2, seeds[0], 2, num_workers=0, cache_dir=cache).run(lh1.policy, lh1.spec)
    (kept,) = cache.glob("*.json")
    kept.write_text(json.dumps({**json.loads(kept.read_text()), "returns": [-7.0, -8.0]}))   # a mark
    ckpt = MethodCheckpoint("MAP-TCA", tmp_path / "policy.pt", lh1.data.reply, "the smoke LH_demo")
    meta = {"horizon": lh1.spec.horizon, "objects": list(lh1.data.objects)}
    _, result, _ = evaluate_method(ckpt, lh1.policy, meta, "lh1", lh1.data.task, lh1.data.objects, seeds, 2, 0,
                                   progress=False, cache_dir=cache)
    assert result.returns.tolist() == [-7.0, -8.0] and len(list(cache.glob("*.json"))) == 1
    # the task's own objects left as () are those objects
    bare = dataclasses.replace(lh1.spec, objects=())
    assert lh1.data.objects == TASKS["lh1"].default_objects
    assert evaluation_key(lh1.policy, bare, seeds, True) == evaluation_key(lh1.policy, lh1.spec, seeds, True)
    other = dataclasses.replace(lh1.spec, trained_objects=variant("lh1_unseen")[1])
    assert evaluation_key(lh1.policy, other, seeds, True) != evaluation_key(lh1.policy, lh1.spec, seeds, True)


def test_an_evaluation_cached_on_another_machine_is_a_miss(lh1, monkeypatch):
    """A fixed policy's float results depend on the CPU's instruction set, so the machine is part of the key."""
    from maptca.eval import cache

    seeds = [20_000]
    here = cache.evaluation_key(lh1.policy, lh1.spec, seeds, True)
    assert cache.evaluation_key(lh1.policy, lh1.spec, seeds, True) == here
    other = {**cache.host_tags(), "host/torch_cpu_capability": "other ISA"}
    monkeypatch.setattr(cache, "host_tags", lambda: other)
    assert cache.evaluation_key(lh1.policy, lh1.spec, seeds, True) != here


def test_a_deterministic_evaluation_key_ignores_only_the_action_std(lh1):
    """The mean does not read the Gaussian's std, so a policy whose std alone changed (BC's residual std, DA-PPO's
    exploration scale) is the same deterministic evaluation; a sampled one, or any other weight, is another."""
    import copy

    import torch

    from maptca.eval.cache import evaluation_key

    seeds, wider = [20_000], copy.deepcopy(lh1.policy)
    with torch.no_grad():
        wider.log_std.add_(0.5)
    assert evaluation_key(wider, lh1.spec, seeds, True) == evaluation_key(lh1.policy, lh1.spec, seeds, True)
    assert evaluation_key(wider, lh1.spec, seeds, False) != evaluation_key(lh1.policy, lh1.spec, seeds, False)
    with torch.no_grad():
        next(p for n, p in wider.named_parameters() if n != "log_std").add_(1e-3)
    assert evaluation_key(wider, lh1.spec, seeds, True) != evaluation_key(lh1.policy, lh1.spec, seeds, True)


def test_traced_episodes_replay_the_evaluation_of_the_same_seeds(lh1):
    from maptca.eval.rollout import evaluate_policy, trace_episodes

    seeds = [10_000, 10_001, 10_002]
    policy = copy.deepcopy(lh1.policy)
    with torch.no_grad():   # distinct per-seed episodes: a policy that moves, so the scenes' returns differ
        policy.head[1].bias.add_(0.3)
    result = evaluate_policy(policy, lh1.spec, seeds, num_envs=3, num_workers=0, progress=False)
    # a recording traces some of the evaluated episodes, stepped together (one batched policy call per step)
    traces = trace_episodes(policy, lh1.spec, [10_000, 10_002])
    assert [t.seed for t in traces] == [10_000, 10_002] and traces[0].plan_keys == result.plan_keys
    assert [len(t.reward) for t in traces] == result.lengths[[0, 2]].tolist()
    assert [t.reward.sum() for t in traces] == pytest.approx(result.returns[[0, 2]].tolist(), rel=1e-5)
    assert [t.done[-1].tolist() for t in traces] == result.done[[0, 2]].tolist()
    assert traces[0].reward.sum() != pytest.approx(traces[1].reward.sum())
    # one env at a time (another batch size: another kernel path on some CPUs) plays the same episodes, to the bit
    alone = evaluate_policy(policy, lh1.spec, seeds, num_envs=1, num_workers=0, progress=False)
    assert alone.returns.tolist() == result.returns.tolist() and alone.done.tolist() == result.done.tolist()
    (single,) = trace_episodes(policy, lh1.spec, [10_001])
    # summed in the evaluation's order, step by step (numpy's sum is pairwise: another rounding in the last bits)
    assert np.cumsum(single.reward)[-1] == result.returns[1]


def test_an_episode_cut_by_an_unstable_simulation_is_counted_and_kept_in_the_cache(lh1, tmp_path):
    from maptca.eval.cache import evaluation_key, load_result
    from maptca.eval.rollout import evaluate_policy
    from maptca.policy.runtime import PolicyEnv, PolicyEnvSpec

    class BlowUpEnv(PolicyEnv):   # an object's velocity blows up on the third step of one seed's episode
        def reset(self, *, seed=None, options=None):
            self.seed_ = seed
            return super().reset(seed=seed)

        def step(self, action):
            if self.seed_ == self.spec_.blow_seed and self.env.steps == 2:
                self.env.data.qvel[-1] = np.nan
            return super().step(action)

    @dataclasses.dataclass(frozen=True)
    class BlowUpSpec(PolicyEnvSpec):
        blow_seed: int = -1

        def __call__(self):
            return BlowUpEnv(self)

    spec = BlowUpSpec(**dataclasses.asdict(lh1.spec), blow_seed=10_001)
    seeds = [10_000, 10_001]
    result = evaluate_policy(lh1.policy, spec, seeds, num_envs=2, num_workers=0, progress=False, cache_dir=tmp_path)
    assert result.unstable.tolist() == [False, True] and result.unstable_episodes() == 1
    assert result.lengths[1] == 3 and result.lengths[0] == lh1.spec.horizon
    kept = load_result(tmp_path, evaluation_key(lh1.policy, spec, seeds, True))
    assert kept.unstable.tolist() == [False, True]


# --- DAgger with the keypose oracle -----------------------------------------------------------------------------
def _oracle(lh1, kind: str = "plain"):
    from maptca.planner.reward import to_pa_steps
    from maptca.train.oracle import KeyposeOracle
    from maptca.train.demos import body_names

    steps = to_pa_steps(lh1.data.reply)
    return steps, KeyposeOracle.fit(lh1.episodes, steps, body_names(lh1.data.lh_demo_root), kind)


def test_keypose_oracle_gives_back_the_demos_rest_pose_and_opens_where_the_demos_opened(lh1):
    from maptca.policy.features import active_row
    from maptca.train.oracle import ORACLE_PAS

    steps, oracle = _oracle(lh1)
    assert sorted(oracle.labels) == [i for i, s in enumerate(steps) if s.pa in ORACLE_PAS]
    assert {s.pa for s in steps} >= {"grasp", "lift", "move", "release"}
    for e in lh1.episodes:
        for i, lab in oracle.labels.items():
            arm = steps[i].arm
            active = np.flatnonzero([active_row(p, oracle.rows[arm]) == i for p in e.progress])
            t0, k = active[0], lab.arm
            anchors = {j: oracle.anchor(j, e.va[t0]) for j in oracle.labels}   # (the other arm's: approximate)
            label = oracle.label(e.va[t0], e.progress[t0], anchors)
            block = label[10 * k:10 * k + 10]
            # the two demos' mean: each demo is within its spread of it
            assert np.abs(block[:3] - e.action[t0, 10 * k:10 * k + 3]).max() <= lab.spread.max() + 1e-5, (i, lab.pa)
            other = next(a for a in oracle.rows if a != arm)
            if active_row(e.progress[t0], oracle.rows[other]) not in oracle.labels:
                assert np.isnan(label[10 * (1 - k):10 * (1 - k) + 10]).all()
            if lab.pa == "release":
                # closed while the object is held above the bowl, open by the end of the step
                assert block[9] == 1.0
                last = oracle.label(e.va[active[-1]], e.progress[active[-1]], {})
                assert last[10 * k + 9] == 0.0, i
            else:
                assert block[9] == 1.0


def test_an_oracle_for_a_policy_that_sees_its_releasing_hand_leaves_the_releases_to_the_demos(lh1):
    """Its releases left to the demos (`leave`): no release label (a frame of an arm on its release is NaN for that
    arm), every other step's label as with them, and another identity (the corrections' run keys differ)."""
    from maptca.policy.features import active_row
    from maptca.train.demos import body_names
    from maptca.train.oracle import KeyposeOracle

    steps, with_releases = _oracle(lh1, "grasps")
    released = [i for i, s in enumerate(steps) if s.pa == "release"]
    without = KeyposeOracle.fit(lh1.episodes, steps, body_names(lh1.data.lh_demo_root), "grasps", leave=released)
    assert released and set(with_releases.labels) - set(without.labels) == set(released)
    assert without.identity != with_releases.identity and "release" not in without.identity
    e = lh1.episodes[0]
    for i in released:
        arm = steps[i].arm
        t = next(t for t, p in enumerate(e.progress) if active_row(p, without.rows[arm]) == i)
        k = ["left", "right"].index(arm)
        assert np.isfinite(with_releases.label(e.va[t], e.progress[t], {})[10 * k:10 * k + 10]).all()
        label = without.label(e.va[t], e.progress[t], {j: without.anchor(j, e.va[t]) for j in without.labels})
        assert label is None or np.isnan(label[10 * k:10 * k + 10]).all()


def test_the_stages_oracles_leave_only_the_releases_into_the_named_containers_to_the_demos(lh1, task_data):
    """demo_releases: lh2's oracles (both fruits let go into the drawer) label no release with the drawer named,
    every release with the tray alone or nothing named; lh1's (into a bowl) every release whatever is named. The
    chains' run keys tell them apart by the oracle's identity (what it labels), so the field itself stays out of
    them; a container that does not slide is refused by name."""
    from maptca.train.bc_stage import fit_oracles
    from maptca.train.dagger import DAggerConfig

    lh2 = task_data("lh2", SIZES, scripted=True)
    for t, into in ((lh2, "drawer"), (lh1, None)):
        releases = {i for i, s in enumerate(t.data.pa_steps) if s.pa == "release"}
        for named in ((), ("tray",), ("drawer",), ("drawer", "tray")):
            dagger = DAggerConfig(rounds=1, oracles=("plain", "grasps"), demo_releases=named)
            for oracle in fit_oracles(t.data, t.episodes, {}, dagger):
                left = releases - set(oracle.labels)
                assert left == (releases if into in named else set()), (t.data.partition, named)
    assert DAggerConfig(demo_releases=["tray"]).chain_fields(1.5) == DAggerConfig().chain_fields(1.5)
    assert DAggerConfig(demo_releases=["tray", "drawer"]).demo_releases == ("drawer", "tray")
    with pytest.raises(ValueError, match=r"DAggerConfig.demo_releases must name containers from \['drawer', 'tray'\]"
                                         r", each once; got \['bowl'\]"):
        DAggerConfig(demo_releases=["bowl"])
    with pytest.raises(ValueError, match=r"DAggerConfig.demo_releases must be a list of containers .*; got 'tray'"):
        DAggerConfig(demo_releases="tray")


def test_keypose_oracle_leaves_an_arm_stalled_on_its_step_unlabelled(lh1):
    from maptca.policy.features import active_row
    from maptca.train.dagger import DAggerConfig

    steps, oracle = _oracle(lh1)
    nb = oracle.n_bodies
    assert nb == (lh1.episodes[0].va.shape[1] - 3) // 7
    for i, lab in oracle.labels.items():
        k, arm = lab.arm, steps[i].arm
        runs = [e.va[[active_row(p, oracle.rows[arm]) == i for p in e.progress], 7 * nb + 1 + k]
                for e in lh1.episodes]
        assert lab.longest == pytest.approx(max(r.max() for r in runs if len(r)))   # the demos' longest run
        e = next(e for e in lh1.episodes if any(active_row(p, oracle.rows[arm]) == i for p in e.progress))
        t0 = next(t for t, p in enumerate(e.progress) if active_row(p, oracle.rows[arm]) == i)
        anchors = {j: oracle.anchor(j, e.va[t0]) for j in oracle.labels}
        frame = e.va[t0].copy()
        for clock, labelled in ((1.49 * lab.longest, True), (1.51 * lab.longest, False)):
            frame[7 * nb + 1 + k] = clock
            label = oracle.label(frame, e.progress[t0], anchors, stall_factor=1.5)
            block = None if label is None else label[10 * k:10 * k + 10]
            assert (block is not None and np.isfinite(block).all()) == labelled, (i, lab.pa, clock)
    for bad, match in (((0,), r"stall_factors.*> 0.*got 0"), ((), r"stall_factors.*at least one"),
                       ((1.5, 1.5), r"stall_factors.*twice")):
        with pytest.raises(ValueError, match=match):
            DAggerConfig(stall_factors=bad)
    for bad in ((), ("plain", "plain"), (False,), ("yes",), "plain"):
        with pytest.raises(ValueError, match=r"oracles.*got"):
            DAggerConfig(oracles=bad)
    with pytest.raises(ValueError, match=r"stall_factors must be a list or tuple; got 1.5"):
        DAggerConfig(stall_factors=1.5)


def test_keypose_oracle_labels_a_grasp_with_the_demos_mean_trajectory_relative_to_the_object(lh1):
    from maptca.policy.features import active_row
    from maptca.train.demos import body_names

    steps, oracle = _oracle(lh1, "grasps")
    _, plain = _oracle(lh1)
    nb, bodies = oracle.n_bodies, body_names(lh1.data.lh_demo_root)
    grasps = [i for i, s in enumerate(steps) if s.pa == "grasp"]
    assert grasps and all(f"{i}:grasp~trajectory" in oracle.identity for i in grasps)
    assert not any(i in plain.labels for i in grasps) and "grasp" not in plain.identity   # opt-in
    for i in grasps:
        lab, arm, body = oracle.labels[i], steps[i].arm, bodies.index(steps[i].body)
        k = lab.arm
        assert lab.ref_body == body
        actives = [np.flatnonzero([active_row(p, oracle.rows[arm]) == i for p in e.progress]) for e in lh1.episodes]
        # each demo's action relative to where the object was when its grasp began
        runs = [e.action[a, 10 * k:10 * k + 10] - np.r_[e.va[a[0], 7 * body:7 * body + 3], np.zeros(7)]
                for e, a in zip(lh1.episodes, actives)]
        e, t0 = lh1.episodes[1], actives[1][0]
        shifted = e.va[t0].copy()
        shifted[7 * body:7 * body + 3] += (0.03, -0.02, 0.0)   # the object elsewhere: the label follows it
        anchors = {j: oracle.anchor(j, shifted) for j in oracle.labels}   # (the other arm's too)
        assert np.allclose(anchors[i], shifted[7 * body:7 * body + 3])
        for tau in (0, min(len(r) for r in runs) // 2, len(lab.trajectory) + 5):
            frame = shifted.copy()
            frame[7 * nb + 1 + k] = tau / 100
            label = oracle.label(frame, e.progress[t0], anchors)[10 * k:10 * k + 10]
            expected = np.mean([r[min(tau, len(r) - 1)] for r in runs], 0) + np.r_[anchors[i], np.zeros(7)]
            assert np.allclose(label, expected, atol=1e-5), (i, tau)
        # the demos open the hand at the start and close it by the end
        assert lab.trajectory[0, 9] < 0.5 < lab.trajectory[-1, 9]


def test_a_placement_is_the_least_squares_fit_of_where_an_object_rests_on_where_the_others_lie():
    from maptca.train.oracle import PLACE_MIN_EXPLAINED, Placement

    rng = np.random.default_rng(0)
    frames, origins = [], []
    coef = np.array([[0.01, -0.02], [-0.6, 0.1], [0.2, -0.9]])   # b = origin + [1, a - mean] @ coef
    a = rng.normal(0, 0.02, (16, 2))
    for ai in a:
        origin = rng.normal(0, 0.05, 2)
        frame = np.zeros(7 * 2 + 3, np.float32)
        frame[0:2] = origin + ai
        frame[7:9] = origin + np.r_[1.0, ai - a.mean(0)] @ coef + rng.normal(0, 1e-4, 2)
        frames.append(frame)
        origins.append(origin)
    place = Placement.fit(1, [0], frames, origins)
    np.testing.assert_allclose(place.coef, coef, atol=3e-3)
    assert place.explained > 0.99 >= PLACE_MIN_EXPLAINED and (place.residual < 3e-4).all()
    np.testing.assert_allclose(place.destination(frames[3], origins[3]), frames[3][7:9], atol=1e-3)
    # where the other object says nothing of where this one rests, the fit explains next to nothing
    for f in frames:
        f[7:9] = rng.normal(0, 0.02, 2)
    assert Placement.fit(1, [0], frames, origins).explained < PLACE_MIN_EXPLAINED


def test_a_placing_oracle_sends_the_hand_where_the_object_is_to_rest_plus_its_offset_in_the_hand(lh1):
    from maptca.policy.features import active_row
    from maptca.train.oracle import Placement
    from maptca.train.demos import body_names

    steps, placing = _oracle(lh1, "place")
    _, plain = _oracle(lh1)
    bodies = body_names(lh1.data.lh_demo_root)
    a, b = bodies.index("obj_a"), bodies.index("obj_b")
    # lh1: the second fruit's move and release go into the bowl that holds the first; the first's go into an empty
    # one, and keep the hand's label
    second = [i for i, s in enumerate(steps) if s.body == "obj_b" and s.pa in ("move", "release")]
    first = [i for i, s in enumerate(steps) if s.body == "obj_a" and s.pa in ("move", "release")]
    assert len(second) == len(first) == 2
    ends = [e.va[-1] for e in lh1.episodes]
    by_hand = Placement.fit(b, [a], ends, [np.zeros(2)] * len(ends))   # the bowl is not in the VA: the world's
    for i in second:
        place = placing.labels[i].place
        assert place.others == (a,) and place.body == b and f"{i}:{steps[i].pa}~place[{a}]" in placing.identity
        np.testing.assert_allclose(place.coef, by_hand.coef)
    assert all(placing.labels[i].place is None for i in first) and placing.identity != plain.identity
    e = lh1.episodes[0]
    for i in second + first:
        k, arm = placing.labels[i].arm, steps[i].arm
        t0 = next(t for t, p in enumerate(e.progress) if active_row(p, placing.rows[arm]) == i)
        anchors = {j: placing.anchor(j, e.va[t0]) for j in placing.labels}
        hands = np.array([[0.1, 0.2, 0.9], [0.3, -0.1, 0.95]])
        got = placing.label(e.va[t0], e.progress[t0], anchors, hands=hands)[10 * k:10 * k + 10]
        want = plain.label(e.va[t0], e.progress[t0], anchors)[10 * k:10 * k + 10]
        if i in first:
            np.testing.assert_array_equal(got, want)
            continue
        # the plane's position: where the object is to rest, plus the hand's offset from it now; the rest as
        # the hand's label
        body = placing.labels[i].place.body
        xy = placing.labels[i].place.destination(e.va[t0], np.zeros(2)) + hands[k, :2] - e.va[t0, 7 * body:7 * body + 2]
        np.testing.assert_allclose(got[:2], xy, atol=1e-6)
        np.testing.assert_array_equal(got[2:], want[2:])
        with pytest.raises(ValueError, match=rf"plan step {i} \({steps[i].pa}\) is placed: it needs `hands`"):
            placing.label(e.va[t0], e.progress[t0], anchors)


def test_a_placing_oracle_fits_where_an_object_rests_on_the_last_frame_that_shows_it(lh1):
    """With hide_pushed a demo can end on frames that hide the placed objects (lh4's tray push is its last step):
    the placement is fitted on the last frame that shows them, as if the hidden tail were not there."""
    from maptca.planner.reward import to_pa_steps
    from maptca.train.oracle import KeyposeOracle
    from maptca.train.demos import body_names

    steps, placing = _oracle(lh1, "place")
    nb = placing.n_bodies
    tailed = []
    for e in lh1.episodes:
        tail = np.repeat(e.va[-1:], 3, axis=0)
        tail[:, :7 * nb] = np.nan
        tailed.append(dataclasses.replace(e, va=np.concatenate([e.va, tail]),
                                          progress=np.concatenate([e.progress, np.repeat(e.progress[-1:], 3, 0)]),
                                          r_now=np.concatenate([e.r_now, np.repeat(e.r_now[-1:], 3)]),
                                          action=np.concatenate([e.action, np.repeat(e.action[-1:], 3, 0)])))
    hidden_end = KeyposeOracle.fit(tailed, to_pa_steps(lh1.data.reply), body_names(lh1.data.lh_demo_root), "place")
    placed = [i for i, lab in placing.labels.items() if lab.place is not None]
    assert placed
    for i in placed:
        np.testing.assert_allclose(hidden_end.labels[i].place.coef, placing.labels[i].place.coef)
        np.testing.assert_allclose(hidden_end.labels[i].place.mean, placing.labels[i].place.mean)


def test_the_policy_env_reports_each_hands_grasp_site_for_the_oracle(lh1):
    from maptca.policy.runtime import PolicyEnv

    env = PolicyEnv(lh1.spec)
    try:
        obs, _ = env.reset(seed=3)
        sites = [env.env.h.site_id[f"{arm}_grasp"] for arm in ("left", "right")]
        np.testing.assert_allclose(obs["hands"], env.env.data.site_xpos[sites], atol=1e-6)
        assert obs["hands"].shape == (2, 3) and obs["hands"][0, 1] != obs["hands"][1, 1]
        start = obs["hands"].copy()
        target = lh1.episodes[0].action[0].copy().reshape(2, 10)   # a demo's first targets, both hands 8 cm higher
        target[:, :3] = start + (0.0, 0.0, 0.08)
        for _ in range(20):
            obs, *_ = env.step(target.reshape(-1))
        np.testing.assert_allclose(obs["hands"], env.env.data.site_xpos[sites], atol=1e-6)
        assert (obs["hands"][:, 2] > start[:, 2] + 0.04).all()   # the hands rose, and the observation with them
    finally:
        env.close()


def test_a_placing_chain_that_places_nothing_is_the_plain_chain(dagger_runs, lh1, monkeypatch):
    from dataclasses import replace

    import maptca.train.oracle as oracle_module
    from maptca.train.dagger import train_with_corrections

    monkeypatch.setattr(oracle_module, "PLACE_MIN_EXPLAINED", 1.5)   # no fit explains that much: nothing placed
    _, unplaced = _oracle(lh1, "place")
    assert unplaced.identity == dagger_runs.oracle.identity and unplaced.kind == "place"
    dagger = replace(dagger_runs.dagger, stall_factors=(1.5,), oracles=("plain", "place"))
    policies, candidates, result = train_with_corrections(*dagger_runs.args[:4], dagger, lh1.spec,
                                                          [dagger_runs.oracle, unplaced], dagger_runs.tmp / "full",
                                                          "key", _chain_keys(dagger), num_workers=1)
    assert [c.name for c in candidates] == ["bc", "round1/stall1.5", "round1/stall1.5-place"]
    assert candidates[2] == replace(candidates[1], oracle="place") and policies[2] is policies[1]
    assert len(result.history) == 60   # BC's and the plain chain's trainings, resumed finished; none for "place"
    assert not (dagger_runs.tmp / "full" / "corrections_round1_stall1.5-place.pt").exists()


def test_keypose_oracle_labels_a_push_with_the_demos_mean_trajectory_as_far_into_the_step(lh1):
    from maptca.policy.features import active_row
    from maptca.train.oracle import KeyposeOracle
    from maptca.train.demos import body_names

    steps, plain = _oracle(lh1)
    # lh1 has no push: its last release is called one, so that its frames are fitted as a push's trajectory
    i = max(j for j, s in enumerate(steps) if s.pa == "release")
    steps = [dataclasses.replace(s, pa="push") if j == i else s for j, s in enumerate(steps)]
    oracle = KeyposeOracle.fit(lh1.episodes, steps, body_names(lh1.data.lh_demo_root))
    lab, nb = oracle.labels[i], oracle.n_bodies
    k, arm = lab.arm, steps[i].arm
    assert f"{i}:push~trajectory" in oracle.identity and oracle.identity != plain.identity
    actives = [np.flatnonzero([active_row(p, oracle.rows[arm]) == i for p in e.progress]) for e in lh1.episodes]
    runs = [e.action[a, 10 * k:10 * k + 10] for e, a in zip(lh1.episodes, actives)]
    assert lab.trajectory.shape == (max(len(r) for r in runs), 10) and lab.ref_body is None
    e, t0 = lh1.episodes[0], actives[0][0]
    anchors = {j: oracle.anchor(j, e.va[t0]) for j in oracle.labels}
    assert oracle.anchor(i, e.va[t0]) is None
    for tau in (0, min(len(r) for r in runs) // 2, len(lab.trajectory) - 1, len(lab.trajectory) + 5):
        frame = e.va[t0].copy()
        frame[7 * nb + 1 + k] = tau / 100   # the arm's phase clock (CLOCK_SCALE steps per unit)
        label = oracle.label(frame, e.progress[t0], anchors)
        # by hand: the demos' mean action that far into the step, a shorter demo holding its last; past the
        # longest, the end
        expected = np.mean([r[min(tau, len(r) - 1)] for r in runs], 0)
        assert np.allclose(label[10 * k:10 * k + 10], expected, atol=1e-5), tau
    frame[7 * nb + 1 + k] = 1.51 * lab.longest
    label = oracle.label(frame, e.progress[t0], anchors, stall_factor=1.5)
    assert label is None or np.isnan(label[10 * k:10 * k + 10]).all()   # stalled


def test_bc_loss_leaves_out_unlabelled_action_entries(lh1):
    from maptca.train.bc import bc_loss
    from maptca.train.demos import Samples
    from maptca.train.losses import demo_loss

    policy = copy.deepcopy(lh1.policy)
    b = lh1.samples.take(slice(0, 8))
    full = bc_loss(policy, b)
    mean, _ = policy(b.va, b.progress, b.r_now)
    target = policy.normalize_action(b.action)
    assert torch.equal(full, demo_loss(mean, target, 1.0))
    action = b.action.clone()
    action[:, 10:] = float("nan")   # the right arm unlabelled
    masked = bc_loss(policy, Samples(b.va, b.progress, b.r_now, action))
    by_hand = (mean[:, :10] - target[:, :10]).pow(2).sum(-1).mean().detach()
    assert torch.isfinite(masked) and float(masked.detach()) == pytest.approx(float(by_hand), rel=1e-6)
    assert float(masked) < float(full)
    masked.backward()
    assert all(torch.isfinite(p.grad).all() for p in policy.parameters() if p.grad is not None)


def _chain_keys(dagger) -> dict:
    """Each chain's run key from its fields, as the BC stage derives them (there from the inputs' key too)."""
    return {cap: f"key/{json.dumps(dagger.chain_fields(cap))}" for cap in dagger.stall_factors}


@pytest.fixture(scope="module")
def dagger_runs(lh1, tmp_path_factory):
    """BC then one DAgger round per stall cap (1.5, none) on the smoke lh1 demos, uninterrupted, and interrupted
    in the capped chain's training (after its corrections were kept) then resumed."""
    from maptca.train.dagger import DAggerConfig, train_with_corrections

    tmp = tmp_path_factory.mktemp("dagger")
    _, oracle = _oracle(lh1)
    W, S = lh1.policy.config.window, lh1.policy.config.max_plan_steps
    train, val = to_samples(lh1.episodes[:1], W, S), to_samples(lh1.episodes[1:], W, S)
    bc = BCConfig(epochs=30, batch_size=64, lr=1e-3, threads=1)   # enough for the policy to reach the lifts
    dagger = DAggerConfig(rounds=1, episodes=2, num_envs=2, stride=2, stall_factors=(1.5, None))
    build = lambda: build_policy(lh1.episodes, lh1.data.reply, embed_plan(lh1.data.reply, lh1.data.objects,
                                                                          lh1.embedder), SIZES, seed=0)
    args = (build, train, val, bc, dagger, lh1.spec, [oracle])
    fulls, candidates, ref = train_with_corrections(*args, tmp / "full", "key", _chain_keys(dagger), num_workers=1)
    full = fulls[1]   # the capped chain's round
    # the interrupted run's first training is the same BC: its finished state is copied in (the rollouts and the
    # second training run again)
    (tmp / "part").mkdir()
    shutil.copy(tmp / "full" / "training_state_round0.pt", tmp / "part")
    with pytest.raises(Interrupt):
        train_with_corrections(*args, tmp / "part", "key", _chain_keys(dagger), num_workers=1,
                               on_epoch_end=_interrupt_after(35))
    kept = load_file(tmp / "part" / "corrections_round1_stall1.5.pt")
    seen = []
    resumed, candidates2, res = train_with_corrections(*args, tmp / "part", "key", _chain_keys(dagger),
                                                       num_workers=1, on_epoch_end=seen.append)
    return SimpleNamespace(full=full, fulls=fulls, ref=ref, n=candidates[1].corrections, kept=kept,
                           resumed=resumed, res=res, candidates=candidates, candidates2=candidates2, seen=seen,
                           oracle=oracle, train=train, tmp=tmp, dagger=dagger, args=args)


def test_dagger_labels_only_the_arm_on_an_oracle_step_with_the_oracles_pose(dagger_runs):
    from maptca.policy.features import active_row

    oracle, kept = dagger_runs.oracle, dagger_runs.kept
    assert dagger_runs.n == len(kept["action"]) > 0
    clock = 7 * oracle.n_bodies + 1
    for va, prog, action in zip(kept["va"].numpy(), kept["progress"].numpy(), kept["action"].numpy()):
        for arm, rows in oracle.rows.items():
            i, k = active_row(prog, rows), ("left", "right").index(arm)
            block = action[10 * k:][:10]
            if i in oracle.labels and va[-1, clock + k] <= 1.5 * oracle.labels[i].longest:   # (not stalled)
                assert np.isfinite(block).all() and np.allclose(block[3:9], oracle.labels[i].rotation, atol=1e-6)
                assert block[9] in (0.0, 1.0)
            else:
                assert np.isnan(block).all()


def test_dagger_retrains_fresh_weights_on_demos_and_corrections_and_resumes_to_the_same_policy(dagger_runs):
    ref, res, candidates = dagger_runs.ref, dagger_runs.res, dagger_runs.candidates
    assert [c.name for c in candidates] == ["bc", "round1/stall1.5", "round1/stall-none"]
    assert [r["dagger_round"] for r in ref.history] == [0] * 30 + [1] * 60
    assert [r["dagger_stall"] for r in ref.history] == [None] * 30 + [1.5] * 30 + [None] * 30
    assert [r["epoch"] for r in ref.history] == list(range(1, 91))
    # each chain's training set: the demos twice plus its own corrections
    for c, row in zip(candidates[1:], (ref.history[59], ref.history[89])):
        assert row["train_samples"] == 2 * len(dagger_runs.train) + c.corrections
    assert ref.history[30]["initial_train_loss"] > ref.history[29]["losses/bc_train_loss"]   # fresh weights
    assert res.resumed_from_epoch == 35 and dagger_runs.seen == list(range(36, 91))
    assert dagger_runs.candidates2 == candidates and res.history == ref.history
    for resumed, full in zip(dagger_runs.resumed, dagger_runs.fulls):
        _assert_same_state(resumed.state_dict(), full.state_dict())
    assert np.isfinite(dagger_runs.full.log_std.detach().numpy()).all()


def test_dagger_chains_share_bcs_training_and_the_uncapped_one_labels_what_the_cap_leaves_out(dagger_runs):
    from dataclasses import replace

    from maptca.policy.features import active_row
    from maptca.train.dagger import train_with_corrections

    oracle, tmp = dagger_runs.oracle, dagger_runs.tmp
    capped, uncapped = (load_file(tmp / "full" / f"corrections_round1_{t}.pt") for t in ("stall1.5", "stall-none"))
    # both chains' rounds are driven by BC's policy on the same scenes: the capped corrections are the uncapped
    # ones with every arm past 1.5 times the demos' longest run of its step unlabelled, empty frames dropped
    clock = 7 * oracle.n_bodies + 1
    by_hand = []
    for va, prog, action in zip(uncapped["va"].numpy(), uncapped["progress"].numpy(), uncapped["action"].numpy()):
        action = action.copy()
        for arm, rows in oracle.rows.items():
            i, k = active_row(prog, rows), ("left", "right").index(arm)
            if i in oracle.labels and va[-1, clock + k] > 1.5 * oracle.labels[i].longest:
                action[10 * k:10 * k + 10] = np.nan
        if np.isfinite(action).any():
            by_hand.append(action)
    assert len(uncapped["action"]) >= len(capped["action"]) > 0
    np.testing.assert_array_equal(np.array(by_hand), capped["action"].numpy())
    # another set of caps is trained on BC's finished training (its key holds no DAgger field) and reuses a
    # chain it shares
    dagger = replace(dagger_runs.dagger, stall_factors=(None,))
    args = (*dagger_runs.args[:4], dagger, *dagger_runs.args[5:])
    policies, candidates, result = train_with_corrections(*args, tmp / "full", "key", _chain_keys(dagger),
                                                          num_workers=1)
    assert [c.name for c in candidates] == ["bc", "round1/stall-none"] and candidates[1] == dagger_runs.candidates[2]
    assert result.resumed_from_epoch == 60 and len(result.history) == 60   # both trainings were finished
    for got, want in zip(policies, dagger_runs.fulls[::2]):
        _assert_same_state(got.state_dict(), want.state_dict())


def test_a_second_dagger_round_reuses_the_first_and_is_driven_by_its_policy(dagger_runs, lh1):
    from dataclasses import replace

    from maptca.train.dagger import collect_corrections, train_with_corrections

    tmp, first = dagger_runs.tmp, dagger_runs.candidates[1]
    dagger = replace(dagger_runs.dagger, rounds=2, stall_factors=(1.5,))
    assert _chain_keys(dagger)[1.5] == _chain_keys(dagger_runs.dagger)[1.5]   # the count of rounds is not in a key
    args = (*dagger_runs.args[:4], dagger, *dagger_runs.args[5:])
    policies, candidates, result = train_with_corrections(*args, tmp / "full", "key", _chain_keys(dagger),
                                                          num_workers=1)
    assert [c.name for c in candidates] == ["bc", "round1/stall1.5", "round2/stall1.5"] and candidates[1] == first
    assert result.resumed_from_epoch == 60 and len(result.history) == 90   # BC's and round 1's were finished
    for got, want in zip(policies[:2], dagger_runs.fulls[:2]):
        _assert_same_state(got.state_dict(), want.state_dict())
    # round 2: round 1's policy drives the round's own scenes, and the training set aggregates both rounds
    second = load_file(tmp / "full" / "corrections_round2_stall1.5.pt")
    by_hand = collect_corrections(dagger_runs.fulls[1], lh1.spec, dagger_runs.oracle, dagger.seeds(2),
                                  dagger.num_envs, dagger.stride, 1.5, num_workers=1, progress=False)
    assert len(second["action"]) == candidates[2].corrections - first.corrections > 0
    np.testing.assert_array_equal(by_hand.action.numpy(), second["action"].numpy())
    assert result.history[-1]["train_samples"] == 2 * len(dagger_runs.train) + candidates[2].corrections
    assert result.history[-1]["dagger_round"] == 2


def test_a_grasp_labelled_chain_beside_the_plain_one_reuses_it_and_labels_grasps(dagger_runs, lh1):
    from dataclasses import replace

    from maptca.train.dagger import collect_corrections, train_with_corrections

    tmp, first = dagger_runs.tmp, dagger_runs.candidates[1]
    _, grasping = _oracle(lh1, "grasps")
    dagger = replace(dagger_runs.dagger, stall_factors=(1.5,), oracles=("plain", "grasps"))
    assert dagger.chains == [(1.5, "plain"), (1.5, "grasps")]
    args = (*dagger_runs.args[:4], dagger, lh1.spec)
    with pytest.raises(ValueError, match=r"oracles names \['grasps'\], but `oracles` holds \['plain'\]"):
        train_with_corrections(*args, [dagger_runs.oracle], tmp / "full", "key", _chain_keys(dagger),
                               num_workers=1)
    policies, candidates, result = train_with_corrections(*args, [dagger_runs.oracle, grasping],
                                                          tmp / "full", "key", _chain_keys(dagger), num_workers=1)
    assert [c.name for c in candidates] == ["bc", "round1/stall1.5", "round1/stall1.5-grasps"]
    assert candidates[1] == first and candidates[2].oracle == "grasps"
    assert result.resumed_from_epoch == 60 and len(result.history) == 90   # BC's and the plain chain's were finished
    assert [r["dagger_oracle"] for r in result.history] == ["plain"] * 60 + ["grasps"] * 30
    for got, want in zip(policies[:2], dagger_runs.fulls[:2]):
        _assert_same_state(got.state_dict(), want.state_dict())
    # the grasp chain's round: BC's policy drives the same scenes, the grasp-labelling oracle labels them
    kept = load_file(tmp / "full" / "corrections_round1_stall1.5-grasps.pt")
    by_hand = collect_corrections(dagger_runs.fulls[0], lh1.spec, grasping, dagger.seeds(1), dagger.num_envs,
                                  dagger.stride, 1.5, num_workers=1, progress=False)
    np.testing.assert_array_equal(by_hand.action.numpy(), kept["action"].numpy())
    assert len(kept["action"]) == candidates[2].corrections > first.corrections   # the grasps' frames on top
    assert kept["run_key"].endswith(grasping.identity) and grasping.identity != dagger_runs.oracle.identity


def test_dagger_keeps_the_round_whose_policy_does_best_on_the_validation_scenes(dagger_runs, lh1, tmp_path):
    from dataclasses import replace

    from maptca.eval.rollout import evaluate_policy
    from maptca.train.selection import select_round

    untrained = build_policy(lh1.episodes, lh1.data.reply, embed_plan(lh1.data.reply, lh1.data.objects,
                                                                      lh1.embedder), SIZES, seed=0)
    dagger = replace(dagger_runs.dagger, val_episodes=2, val_seed0=30_000)
    trained = dagger_runs.full
    kept, scores = select_round([untrained, trained], lh1.spec, dagger, tmp_path, num_workers=1)
    by_hand = [evaluate_policy(p, lh1.spec, [30_000, 30_001], num_envs=2, num_workers=1,
                               progress=False).average_pa_success() for p in (untrained, trained)]
    assert scores == pytest.approx(by_hand) and scores[1] > scores[0] and kept == 1
    assert select_round([trained, untrained], lh1.spec, dagger, tmp_path, num_workers=1) == (0, scores[::-1])
    assert select_round([untrained, trained], lh1.spec, replace(dagger, val_episodes=0)) == (1, [])
    assert "val_episodes" not in dagger.training_fields() and "stall_factors" in dagger.training_fields()


def test_the_best_candidates_run_more_validation_scenes_and_the_best_on_all_of_them_is_kept(dagger_runs, lh1,
                                                                                              tmp_path):
    from dataclasses import replace

    from maptca.eval.rollout import evaluate_policy
    from maptca.train.dagger import DAggerConfig
    from maptca.train.selection import revalidate_top

    untrained = build_policy(lh1.episodes, lh1.data.reply, embed_plan(lh1.data.reply, lh1.data.objects,
                                                                      lh1.embedder), SIZES, seed=0)
    trained = dagger_runs.full
    dagger = replace(dagger_runs.dagger, val_episodes=2, val_seed0=30_000, val_top=2, val_more_episodes=3)
    assert dagger.more_val_seeds == [30_002, 30_003, 30_004]   # after the first scenes, none shared
    assert "val_top" not in dagger.training_fields()   # choosing among the trainings retrains nothing
    # the untrained policy twice (the same weights: a chain that trained nothing new) ranked first on the first
    # scenes: the second distinct candidate is the trained one, and the copy runs nothing
    policies, scores = [untrained, trained, copy.deepcopy(untrained)], [0.9, 0.5, 0.9]
    kept, pooled = revalidate_top(policies, scores, lh1.spec, dagger, tmp_path, num_workers=1)
    more = [evaluate_policy(p, lh1.spec, [30_002, 30_003, 30_004], num_envs=2, num_workers=1,
                            progress=False).average_pa_success() for p in (untrained, trained)]
    assert set(pooled) == {0, 1}
    assert pooled[0] == pytest.approx((2 * 0.9 + 3 * more[0]) / 5)
    assert pooled[1] == pytest.approx((2 * 0.5 + 3 * more[1]) / 5)
    assert kept == max(pooled, key=lambda i: (pooled[i], -i))
    # one candidate re-validated: it is kept, whatever the others scored
    assert revalidate_top(policies, [0.1, 0.9, 0.1], lh1.spec, replace(dagger, val_top=1), tmp_path,
                          num_workers=1)[0] == 1
    with pytest.raises(ValueError, match=r"val_top 3 needs validation scenes.*val_more_episodes 0"):
        DAggerConfig(val_top=3, val_more_episodes=0)


def test_bc_stage_with_dagger_logs_every_rounds_epochs_and_its_settings(lh1, tmp_path):
    from mlflow.tracking import MlflowClient

    from assets_defs.training import BCCheckpointConfig, dagger_settings
    from maptca.tracking import Tracker
    from maptca.train.bc_stage import run_bc_stage
    from maptca.train.stages import CheckpointEval

    dagger = dagger_settings(BCCheckpointConfig(dagger_rounds=1, dagger_episodes=1, dagger_envs=1,
                                                dagger_val_episodes=1))
    assert (dagger.rounds, dagger.episodes, dagger.num_envs, dagger.demo_repeat, dagger.val_episodes) == (1, 1, 1, 2, 1)
    tracker = Tracker(tmp_path / "mlflow", "maptca/lh1")
    cfg = BCConfig(epochs=2, batch_size=128, threads=1)
    summary = run_bc_stage(lh1.data, SIZES, cfg, 0.5, tmp_path / "out", tmp_path / "work", tracker, {},
                           CheckpointEval(1, 10_000, num_envs=1), lh1.embedder, dagger=dagger)
    assert [r["dagger_round"] for r in summary["history"]] == [0, 0, 1, 1]
    assert summary["dagger_candidates"] == ["bc", "round1/stall1.5"] and summary["dagger_corrections"][0] == 0
    assert summary["dagger_corrections"][1] >= 0 and (tmp_path / "work" / "corrections_round1_stall1.5.pt").exists()
    run = MlflowClient(tracking_uri=tracker.uri).get_run(summary["mlflow_run_id"])
    assert run.data.params["dagger.rounds"] == "1" and run.data.params["dagger.demo_repeat"] == "2"
    history = MlflowClient(tracking_uri=tracker.uri).get_metric_history(run.info.run_id, "losses/bc_train_loss")
    assert sorted(m.step for m in history) == [1, 2, 3, 4]
    val = MlflowClient(tracking_uri=tracker.uri).get_metric_history(run.info.run_id, "dagger/val_average_pa_success")
    assert [m.value for m in sorted(val, key=lambda m: m.step)] == summary["dagger_val_pa_success"]
    assert len(val) == 2 and summary["dagger_kept"] == summary["dagger_candidates"][
        int(np.argmax(summary["dagger_val_pa_success"]))]


def test_bc_stage_trains_the_kept_chain_again_at_each_extra_seed_and_keeps_the_best(lh1, tmp_path, monkeypatch):
    from mlflow.tracking import MlflowClient

    from maptca.tracking import Tracker
    from maptca.train import bc_stage, stages
    from maptca.train.dagger import DAggerConfig

    # tiny policies all validate at 0, and a tie keeps BC: here the validation keeps the last candidate instead,
    # so that seed 0's DAgger round is what trains again (the scores are the real validation's)
    real = bc_stage.select_round
    monkeypatch.setattr(bc_stage, "select_round",
                        lambda policies, *a, **k: (len(policies) - 1, real(policies, *a, **k)[1]))
    dagger = DAggerConfig(rounds=1, episodes=1, num_envs=1, val_episodes=1)
    tracker = Tracker(tmp_path / "mlflow", "maptca/lh1")
    cfg = BCConfig(epochs=2, batch_size=128, threads=1)
    summary = bc_stage.run_bc_stage(lh1.data, SIZES, cfg, 0.5, tmp_path / "out", tmp_path / "work", tracker, {},
                                  stages.CheckpointEval(1, 10_000, num_envs=1), lh1.embedder, dagger=dagger,
                                  extra_seeds=(1,))
    names, scores = summary["dagger_candidates"], summary["dagger_val_pa_success"]
    # seed 0's candidates as without extra seeds, then the kept one's chain (BC, its round) again at seed 1
    assert names == ["bc", "round1/stall1.5", "seed1/bc", "seed1/round1/stall1.5"] and len(scores) == 4
    assert summary["dagger_kept"] == "seed1/round1/stall1.5" and summary["dagger_corrections"][3] >= 0
    assert {p.name for p in (tmp_path / "work" / "seed1").glob("*.pt")} == {
        "training_state_round0.pt", "training_state_round1_stall1.5.pt", "corrections_round1_stall1.5.pt"}
    assert [r["epoch"] for r in summary["history"]] == list(range(1, 9))
    assert [r.get("stage_seed") for r in summary["history"]] == [None] * 4 + [1] * 4
    # seed 1 is another training (its own split, weights and batches), not a copy of seed 0's
    assert summary["history"][4]["losses/bc_train_loss"] != summary["history"][0]["losses/bc_train_loss"]
    # the summary's samples are the kept seed's split
    held_in, held_out = split_episodes(load_lh_demo(lh1.data.lh_demo_root, lh1.data.task, lh1.data.horizon,
                                                    lh1.data.pa_steps), 0.5, 1)
    W, S = lh1.policy.config.window, lh1.policy.config.max_plan_steps
    assert (summary["train_samples"], summary["val_samples"]) == (len(to_samples(held_in, W, S)),
                                                                  len(to_samples(held_out, W, S)))
    run = MlflowClient(tracking_uri=tracker.uri).get_run(summary["mlflow_run_id"])
    assert run.data.params["extra_seeds"] == "[1]"
    val = MlflowClient(tracking_uri=tracker.uri).get_metric_history(run.info.run_id, "dagger/val_average_pa_success")
    assert [m.value for m in sorted(val, key=lambda m: m.step)] == scores


def test_bc_stage_trains_the_best_chain_again_at_each_extra_seed_where_bc_is_kept(lh1, tmp_path, monkeypatch):
    from maptca.tracking import Tracker
    from maptca.train import bc_stage, stages
    from maptca.train.dagger import DAggerConfig

    # seed 0's validation keeps BC (the first candidate), with the real validation's scores
    real = bc_stage.select_round
    calls = []

    def keep_bc_at_seed_0(policies, *a, **k):
        calls.append(len(policies))
        best, scores = real(policies, *a, **k)
        return (0 if len(calls) == 1 else best), scores

    monkeypatch.setattr(bc_stage, "select_round", keep_bc_at_seed_0)
    dagger = DAggerConfig(rounds=1, episodes=1, num_envs=1, val_episodes=1)
    summary = bc_stage.run_bc_stage(lh1.data, SIZES, BCConfig(epochs=2, batch_size=128, threads=1), 0.5,
                                    tmp_path / "out", tmp_path / "work", Tracker(tmp_path / "mlflow", "maptca/lh1"),
                                    {}, stages.CheckpointEval(1, 10_000, num_envs=1), lh1.embedder, dagger=dagger,
                                    extra_seeds=(1,))
    # seed 1 trains the chain (BC, then its round), not BC alone
    assert summary["dagger_candidates"] == ["bc", "round1/stall1.5", "seed1/bc", "seed1/round1/stall1.5"]
    assert summary["dagger_reseeded"] == "round1/stall1.5" and calls == [2, 4]
    assert (tmp_path / "work" / "seed1" / "corrections_round1_stall1.5.pt").exists()
    from assets_defs.training import _dagger_metadata   # and the Dagster metadata names it

    assert _dagger_metadata(summary)["dagger_reseeded"].text == "round1/stall1.5"


@pytest.mark.parametrize("chosen, scores, expected", [
    (2, [0.5, 0.3, 0.4, 0.4], 2),      # a chain kept: that chain
    (0, [0.5, 0.3, 0.4, 0.4], 2),      # BC kept: the best chain, the earliest of a tie
    (0, [0.5, 0.3, 0.2, 0.45], 3),
    (0, [], 0),                        # no validation: the kept one
])
def test_reseeded_candidate_is_the_kept_chain_or_where_bc_is_kept_the_best_chain(chosen, scores, expected):
    from maptca.train.bc_stage import reseeded_candidate
    from maptca.train.dagger import Candidate

    candidates = [Candidate(0), Candidate(1, 1.5), Candidate(1, None), Candidate(1, None, oracle="grasps")]
    assert reseeded_candidate(candidates, scores, chosen) == expected
    assert reseeded_candidate(candidates[:1], scores[:1], 0) == 0   # BC alone: BC


def test_bc_stage_keeps_the_best_of_its_re_validated_candidates_and_logs_their_scores(lh1, tmp_path):
    from mlflow.tracking import MlflowClient

    from maptca.tracking import Tracker
    from maptca.train import bc_stage, stages
    from maptca.train.dagger import DAggerConfig

    dagger = DAggerConfig(rounds=1, episodes=1, num_envs=1, val_episodes=1, val_top=2, val_more_episodes=1)
    tracker = Tracker(tmp_path / "mlflow", "maptca/lh1")
    summary = bc_stage.run_bc_stage(lh1.data, SIZES, BCConfig(epochs=2, batch_size=128, threads=1), 0.5,
                                  tmp_path / "out", tmp_path / "work", tracker, {},
                                  stages.CheckpointEval(1, 10_000, num_envs=1), lh1.embedder, dagger=dagger)
    names, again = summary["dagger_candidates"], summary["dagger_revalidated"]
    assert names == ["bc", "round1/stall1.5"] and set(again) == set(names)   # both are the top 2
    assert summary["dagger_kept"] == max(names, key=lambda n: (again[n], -names.index(n)))
    run = MlflowClient(tracking_uri=tracker.uri).get_run(summary["mlflow_run_id"])
    pooled = MlflowClient(tracking_uri=tracker.uri).get_metric_history(run.info.run_id,
                                                                        "dagger/val_all_average_pa_success")
    assert [m.value for m in sorted(pooled, key=lambda m: m.step)] == pytest.approx([again[n] for n in names])
    from assets_defs.training import _dagger_metadata   # and the Dagster metadata shows them

    assert _dagger_metadata(summary)["dagger_revalidated"].data == {n: round(v, 3) for n, v in again.items()}
    assert "dagger_revalidated" not in _dagger_metadata({**summary, "dagger_revalidated": {}})


def test_bc_stage_without_dagger_validates_bc_at_each_extra_seed(lh1, tmp_path):
    from maptca.tracking import Tracker
    from maptca.train.dagger import DAggerConfig
    from maptca.train.bc_stage import run_bc_stage
    from maptca.train.stages import CheckpointEval

    summary = run_bc_stage(lh1.data, SIZES, BCConfig(epochs=2, batch_size=128, threads=1), 0.5, tmp_path / "out",
                           tmp_path / "work", Tracker(tmp_path / "mlflow", "maptca/lh1"), {},
                           CheckpointEval(1, 10_000, num_envs=1), lh1.embedder,
                           dagger=DAggerConfig(rounds=0, val_episodes=1), extra_seeds=(3,))
    assert summary["dagger_candidates"] == ["bc", "seed3/bc"] and len(summary["dagger_val_pa_success"]) == 2
    assert (tmp_path / "work" / "seed3" / "training_state.pt").exists()
    assert summary["dagger_kept"] == summary["dagger_candidates"][int(np.argmax(summary["dagger_val_pa_success"]))]


def test_bc_stage_shows_the_releasing_hands_on_a_plan_with_gentle_releases(task_data, tmp_path):
    """release_hands on lh2 (both fruits let go into the drawer): the policy's VA has each hand's closure (two
    entries more than the plain demos'), its params say so (the drawer: the tray named too is not in the plan),
    and its check ran in an env that frames it alike."""
    from maptca.tracking import Tracker
    from maptca.train.checkpoint import load_policy
    from maptca.train.bc_stage import run_bc_stage
    from maptca.train.stages import POLICY_FILE, CheckpointEval

    lh2 = task_data("lh2", SIZES, scripted=True)
    summary = run_bc_stage(lh2.data, {**SIZES, "release_hands": ["drawer", "tray"]},
                           BCConfig(epochs=1, batch_size=128, threads=1), 0.5, tmp_path / "out", tmp_path / "work",
                           Tracker(tmp_path / "mlflow", "maptca/lh2"), {}, CheckpointEval(1, 10_000, num_envs=1),
                           lh2.embedder)
    policy, _ = load_policy(tmp_path / "out" / POLICY_FILE)
    # (only the drawer: lh2 releases into nothing else)
    assert policy.config.release_hands == ("drawer",) and summary["params"]["tca.release_hands"] == ["drawer"]
    assert policy.config.va_dim == lh2.episodes[0].va.shape[1] + 2
    assert summary["eval"]["episodes"] == 1


def test_bc_stage_shows_no_hand_and_hides_nothing_on_a_plan_without_a_push(lh1, tmp_path):
    """lh1 has no push, and lets go into a bowl: push_hands, hide_pushed and release_hands asked for change neither
    its policy's VA nor its run keys."""
    from maptca.tracking import Tracker
    from maptca.train.checkpoint import load_policy
    from maptca.train.bc_stage import run_bc_stage
    from maptca.train.stages import POLICY_FILE, CheckpointEval

    summary = run_bc_stage(lh1.data, {**SIZES, "push_hands": True, "hide_pushed": True,
                                      "release_hands": ["drawer", "tray"]},
                           BCConfig(epochs=1, batch_size=128, threads=1), 0.5, tmp_path / "out", tmp_path / "work",
                           Tracker(tmp_path / "mlflow", "maptca/lh1"), {}, CheckpointEval(1, 10_000, num_envs=1),
                           lh1.embedder)
    policy, _ = load_policy(tmp_path / "out" / POLICY_FILE)
    assert not policy.config.push_hands and not policy.config.hide_pushed and not policy.config.release_hands
    assert not {"tca.push_hands", "tca.hide_pushed", "tca.release_hands"} & set(summary["params"])
    assert policy.config.va_dim == lh1.episodes[0].va.shape[1]


@pytest.mark.parametrize("extra_seeds, val_episodes, bad", [((1,), 0, "val_episodes 0"), ((0,), 1, "[0]"),
                                                            ((2, 2), 1, "[2, 2]")])
def test_bc_stage_rejects_extra_seeds_it_cannot_choose_among(lh1, tmp_path, extra_seeds, val_episodes, bad):
    from maptca.tracking import Tracker
    from maptca.train.dagger import DAggerConfig
    from maptca.train.bc_stage import run_bc_stage
    from maptca.train.stages import CheckpointEval

    with pytest.raises(ValueError, match=re.escape(bad)):
        run_bc_stage(lh1.data, SIZES, BCConfig(epochs=1), 0.5, tmp_path / "out", tmp_path / "work",
                     Tracker(tmp_path / "mlflow", "maptca/lh1"), {}, CheckpointEval(1, 10_000, num_envs=1),
                     lh1.embedder, dagger=DAggerConfig(rounds=1, val_episodes=val_episodes), extra_seeds=extra_seeds)
    assert not (tmp_path / "out").exists()


def test_paired_gain_is_the_mean_per_scene_difference_and_its_standard_error():
    from maptca.eval.rollout import EvalResult, paired_gain

    keys, seeds = ["left/grasp/a", "left/lift/a"], [1, 2, 3, 4]
    base = EvalResult(keys, seeds, np.array([[1, 0], [1, 1], [0, 0], [1, 0]], bool), np.zeros(4), np.zeros(4))
    other = EvalResult(keys, seeds, np.array([[1, 1], [1, 1], [1, 0], [1, 0]], bool), np.zeros(4), np.zeros(4))
    gain, se = paired_gain(base, other)
    # per scene: +0.5, 0, +0.5, 0 -> mean 0.25, sample std 0.2887, standard error 0.1443
    assert gain == pytest.approx(0.25) and se == pytest.approx(np.std([0.5, 0, 0.5, 0], ddof=1) / 2)
    assert gain == pytest.approx(other.average_pa_success() - base.average_pa_success())
    with pytest.raises(ValueError, match="same scenes"):
        paired_gain(base, EvalResult(keys, [5, 6, 7, 8], other.done, np.zeros(4), np.zeros(4)))


def test_dappo_stage_keeps_bcs_policy_when_the_fine_tuned_one_validates_no_better(dagger_runs, lh1, tmp_path):
    from mlflow.tracking import MlflowClient

    from assets_defs.training import training_metadata
    from maptca.eval.rollout import evaluate_policy
    from maptca.tracking import Tracker
    from maptca.train.checkpoint import load_file, load_policy, save_policy
    from maptca.train.dappo_stage import run_dappo_stage
    from maptca.train.stages import FINETUNED_FILE, POLICY_FILE, STATE_FILE, CheckpointEval

    bc = dagger_runs.full   # a policy that reaches the lifts: DA-PPO can move its validation score either way
    bc_dir = tmp_path / "bc"
    save_policy(bc, bc_dir / POLICY_FILE, {"partition": "lh1", "horizon": lh1.data.horizon, "method": "bc"})
    tracker = Tracker(tmp_path / "mlflow", "maptca/lh1")
    cfg = dataclasses.replace(PPO, iterations=1, critic_warmup=0, num_workers=1)
    validation = CheckpointEval(2, 30_000, num_envs=2, num_workers=1)
    summary = run_dappo_stage(lh1.data, bc_dir, cfg, tmp_path / "out", tmp_path / "work", tracker, {},
                              CheckpointEval(1, 20_000, num_envs=1, num_workers=1), validation=validation)
    tuned = copy.deepcopy(bc)
    tuned.load_state_dict(load_file(tmp_path / "work" / STATE_FILE)["policy"])
    assert _changed(bc.state_dict(), tuned.state_dict())   # the fine-tuning ran
    results = {name: evaluate_policy(p, lh1.spec, [30_000, 30_001], num_envs=2, num_workers=1, progress=False)
               for name, p in (("bc", bc), ("dappo", tuned))}
    by_hand = {name: r.average_pa_success() for name, r in results.items()}
    assert summary["val_pa_success"] == pytest.approx(by_hand)
    # the fine-tuned policy replaces BC's only by more than one standard error of the per-scene difference
    diff = results["dappo"].done.mean(1) - results["bc"].done.mean(1)
    gain, se = diff.mean(), diff.std(ddof=1) / np.sqrt(2)
    assert summary["val_gain"] == pytest.approx({"gain": gain, "se": se, "margin": 1.0})
    assert summary["kept"] == ("dappo" if gain > se else "bc")
    saved, meta = load_policy(tmp_path / "out" / POLICY_FILE)
    assert meta["method"] == "dappo"
    assert not _changed(saved.state_dict(), (bc if summary["kept"] == "bc" else tuned).state_dict())
    # the fine-tuned policy stays on disk where BC's is the checkpoint, and the summary names its file
    assert (tmp_path / "out" / FINETUNED_FILE).exists() == (summary["kept"] == "bc")
    finetuned, _ = load_policy(tmp_path / "out" / summary["finetuned_policy"])
    assert not _changed(finetuned.state_dict(), tuned.state_dict())
    shown = training_metadata(summary, tmp_path / "out")   # the asset's Dagster metadata points at it
    assert shown["kept"] == summary["kept"]
    assert shown["finetuned_policy"].path == str(tmp_path / "out" / summary["finetuned_policy"])
    run = MlflowClient(tracking_uri=tracker.uri).get_run(summary["mlflow_run_id"])
    assert run.data.metrics["val/average_pa_success_bc"] == pytest.approx(by_hand["bc"])
    assert run.data.metrics["val/average_pa_success"] == pytest.approx(by_hand["dappo"])
    # with no margin, any gain (the training resumed finished: the same fine-tuned policy)
    anygain = run_dappo_stage(lh1.data, bc_dir, cfg, tmp_path / "out3", tmp_path / "work", tracker, {},
                              CheckpointEval(1, 20_000, num_envs=1, num_workers=1), validation=validation, val_margin=0)
    assert anygain["kept"] == ("dappo" if gain > 0 else "bc") and anygain["val_gain"]["margin"] == 0
    assert not _changed(load_policy(tmp_path / "out3" / anygain["finetuned_policy"])[0].state_dict(),
                        tuned.state_dict())
    without = run_dappo_stage(lh1.data, bc_dir, cfg, tmp_path / "out2", tmp_path / "work", tracker, {},
                              CheckpointEval(1, 20_000, num_envs=1, num_workers=1))
    assert without["kept"] == "dappo" and without["val_pa_success"] == {}
    assert without["finetuned_policy"] == POLICY_FILE and not (tmp_path / "out2" / FINETUNED_FILE).exists()
    assert not _changed(load_policy(tmp_path / "out2" / POLICY_FILE)[0].state_dict(), tuned.state_dict())


def test_a_push_stroke_is_fitted_on_the_fists_drive_and_labels_the_push_from_where_the_hand_is():
    """The stroke is fitted on the frames where the body moves with the fist closed (not where the hand, still
    opening, bumps it), the approach on the fist's lowest target before it. The label: through the body from behind
    it at the push height; to the approach from behind it at another height; straight up from in front of it; over
    to behind it once up."""
    from maptca.sim.plans import PAStep
    from maptca.train.oracle import PUSH_LEAD, PUSH_TOL, KeyposeOracle, PushStroke, StepLabel

    def demo(start, bump):
        """One body (VA: 7 + time + 2 clocks); 6 frames with the hand open (the body bumped by `bump` a frame), 4
        with the fist over (2 at 0.80, 2 at 0.75) and 12 of stroke, 5 mm a frame, the fist's target 12 cm behind
        the body and 5 cm up."""
        x = np.concatenate([start + bump * np.arange(6), np.full(4, start + 6 * bump),
                            start + 6 * bump + 0.005 * np.arange(1, 13)])
        va = np.zeros((22, 10))
        va[:, 0], va[:, 2] = x, 0.7
        act = np.zeros((22, 10))
        act[:, 0], act[:, 1], act[:, 2] = x - 0.12, 0.04 + 0.01 * start, 0.75
        act[:, 3:9] = start + 0.01 * np.arange(22)[:, None]
        act[:6, 1] = -0.2                      # on its way round, off to the side
        act[6:8, 0], act[6:8, 2] = x[6:8] - 0.2, 0.80
        act[8:10, 0] = x[8:10] - 0.2 + 0.001 * start
        act[10:, 0] += 0.002 * np.arange(12)   # the target draws ahead as the stroke goes on
        act[6:, 9] = 1.0
        return va, act

    runs = [demo(0.2, 0.002), demo(0.25, 0.0)]
    stroke = PushStroke.fit(0, runs)
    # by hand: the frames whose next moves the body on, with the fist closed (from the last over it)
    strokes = [a[9:21, :3] - v[9:21, :3] for v, a in runs]
    np.testing.assert_allclose(stroke.offset, np.concatenate(strokes).mean(0), atol=1e-9)
    np.testing.assert_allclose(stroke.direction, [1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(stroke.approach, np.mean([a[8, :3] - v[8, :3] for v, a in runs], 0), atol=1e-9)
    np.testing.assert_allclose(stroke.rotation, np.concatenate([a[9:21, 3:9] for _, a in runs]).mean(0), atol=1e-9)
    assert stroke.clearance == pytest.approx(0.05) and stroke.closure == 1.0
    assert PushStroke.fit(0, [(v[:6], a[:6]) for v, a in runs]) is None   # bumped, never driven
    trajectory = np.tile(np.arange(10.0), (30, 1))
    oracle = KeyposeOracle({0: StepLabel(1, "push", None, trajectory[-1, :3], trajectory[-1, 3:9], np.zeros(3), 1.0,
                                         trajectory=trajectory, stroke=stroke)},
                           [PAStep("right", "push", "drawer", None)], 1)
    va, progress = runs[0][0][8].copy(), np.array([[0.0, 1.0, 0.0]])
    body, a, c = va[:3], stroke.approach, stroke.offset
    hands = np.zeros((2, 3))

    def label(hand):
        hands[1] = hand
        out = oracle.label(va, progress, {}, hands=hands)
        assert np.isnan(out[:10]).all() and out[19] == 1.0
        np.testing.assert_allclose(out[13:19], stroke.rotation)
        return out[10:13]

    drive = body + c + [PUSH_LEAD, 0.0, 0.0]
    np.testing.assert_allclose(label(body + a), drive, atol=1e-9)                       # at the approach
    np.testing.assert_allclose(label(body + c + [0.01, 0.0, 0.01]), drive, atol=1e-9)   # in the stroke
    np.testing.assert_allclose(label(body + a + [0.0, 0.0, 0.04]), body + a, atol=1e-9)   # behind, above
    inside = body + [0.0, 0.0, a[2] - 0.03]                                             # in the drawer, low
    np.testing.assert_allclose(label(inside), [inside[0], inside[1], body[2] + a[2] + 0.05], atol=1e-9)
    up = body + [0.0, 0.0, a[2] + 0.05 - 0.5 * PUSH_TOL]
    np.testing.assert_allclose(label(up), body + a + [0.0, 0.0, 0.05], atol=1e-9)      # over to behind it
    aside = body + a + [0.0, 2 * PUSH_TOL, 0.0]                                          # behind it but off the line
    np.testing.assert_allclose(label(aside), [aside[0], aside[1], body[2] + a[2] + 0.05], atol=1e-9)
    assert "0:push~trajectory~stroke" == oracle.identity
    with pytest.raises(ValueError, match=r"plan step 0 \(push\) is stroked: it needs `hands`"):
        oracle.label(va, progress, {})


def test_the_demos_push_frames_are_relabelled_with_the_strokes_label_from_the_hand_they_show():
    """`fit_strokes` fits a free push's stroke on the demos' own frames (a grasped body's push gets none), and
    `relabel_pushes` gives each of the step's frames the oracle's label from the hand in the frame's last
    entries; other frames and the other arm keep theirs."""
    from maptca.policy.features import pushing_hand
    from maptca.sim.plans import PAStep
    from maptca.train.oracle import PushStroke, fit_strokes, relabel_pushes
    from maptca.train.demos import DemoEpisode

    T = 30
    x = np.concatenate([np.full(14, 0.2), 0.2 + 0.005 * np.arange(1, 17)])   # the drawer, driven from frame 14
    va = np.zeros((T, 7 + 3 + 6))
    va[:, 0], va[:, 2] = x, 0.7
    va[:, -3:] = np.stack([x - 0.13, np.full(T, 0.04), np.full(T, 0.8)], 1)   # the right hand
    va[:, -3] = np.where(np.arange(T) < 10, x - 0.05, va[:, -3])              # in front of it at first
    action = np.random.default_rng(0).normal(size=(T, 20))
    action[:, 10:13] = va[:, -3:] + [0.005, 0.0, -0.05]                      # the fist's targets
    action[:8, 12] = 0.8
    action[8:, 19] = 1.0
    progress = np.zeros((T, 2, 3))
    progress[:5, 0, 1] = 1.0    # the right arm's grasp first (of another body), then its push
    progress[5:, 1, 1] = 1.0
    hands = np.stack([np.zeros((T, 3)), pushing_hand(va, 1)], 1)
    e = DemoEpisode(va, progress, np.zeros(T), action, hands=hands)
    steps = [PAStep("right", "grasp", "obj_a", None), PAStep("right", "push", "drawer", None)]
    strokes = fit_strokes([e], steps, ["drawer"])
    assert list(strokes) == [1]
    expected = PushStroke.fit(0, [(va[5:], action[5:, 10:20])])
    np.testing.assert_allclose(strokes[1].offset, expected.offset)
    np.testing.assert_allclose(strokes[1].approach, expected.approach)
    (out,) = relabel_pushes([e], steps, strokes)
    for t in range(T):
        if t < 5:
            np.testing.assert_array_equal(out.action[t], action[t])
            continue
        np.testing.assert_allclose(out.action[t, 10:13], strokes[1].label(va[t], hands[t, 1]))
        np.testing.assert_allclose(out.action[t, 13:19], strokes[1].rotation)
        assert out.action[t, 19] == strokes[1].closure
        np.testing.assert_array_equal(out.action[t, :10], action[t, :10])
    assert not np.array_equal(out.action[5:, 10:13], action[5:, 10:13]) and e.action is action   # a copy
    held = [PAStep("right", "grasp", "drawer", None), PAStep("right", "push", "drawer", None)]
    assert fit_strokes([e], held, ["drawer"]) == {}


# --- ensembles of candidates ------------------------------------------------------------------------------------
def _shifted(policy, offset: float):
    """A copy of `policy` whose action normalisation is moved: the same net, other env commands."""
    other = copy.deepcopy(policy)
    with torch.no_grad():
        other.action_mean += offset
        other.action_std *= 1.5
    return other


def test_an_ensemble_commands_the_mean_of_its_members_commands_and_saves_as_one_policy_file(lh1, dagger_runs,
                                                                                            tmp_path):
    from maptca.eval.cache import policy_digest
    from maptca.policy.ensemble import TCAEnsemble
    from maptca.policy.tca import TCAPolicy

    members = [lh1.policy, dagger_runs.full, _shifted(dagger_runs.full, 0.05)]
    ensemble = TCAEnsemble(members)
    s = lh1.samples.take(slice(0, 5))
    with torch.no_grad():
        mean, value = ensemble(s.va, s.progress, s.r_now)
        outs = [m(s.va, s.progress, s.r_now) for m in members]
    # every member's command in env units (each its own action normalisation), averaged
    by_hand = torch.stack([m.env_action(o[0]) for m, o in zip(members, outs)]).mean(0)
    torch.testing.assert_close(ensemble.env_action(mean), by_hand)
    torch.testing.assert_close(value, torch.stack([o[1] for o in outs]).mean(0))
    assert not torch.allclose(ensemble.env_action(mean), members[0].env_action(outs[0][0]))
    # the medoid: per row and arm, the member's command with the least summed distance to the others' (in the
    # first member's normalised units), taken whole
    for order in ([0, 1, 2], [2, 0, 1]):   # whichever member comes first
        ms, os_ = [members[i] for i in order], [outs[i] for i in order]
        medoid = TCAEnsemble(ms, combine="medoid")
        with torch.no_grad():
            picked = medoid.env_action(medoid(s.va, s.progress, s.r_now)[0])
        commands = [m.env_action(o[0]) for m, o in zip(ms, os_)]
        z = [ms[0].normalize_action(c).numpy() for c in commands]
        for row in range(len(picked)):
            for cols in (slice(0, 10), slice(10, 20)):   # each arm's command
                cost = [sum(np.linalg.norm(z[i][row, cols] - z[j][row, cols]) for j in range(3)) for i in range(3)]
                torch.testing.assert_close(picked[row, cols], commands[int(np.argmin(cost))][row, cols])
    for combine, policy in (("mean", ensemble), ("medoid", medoid)):   # one file, its rule kept
        save_policy(policy, tmp_path / f"{combine}.pt", {"method": "bc"})
        loaded, meta = load_policy(tmp_path / f"{combine}.pt")
        assert isinstance(loaded, TCAEnsemble) and len(loaded.members) == 3 and meta == {"method": "bc"}
        assert loaded.combine == combine and policy_digest(loaded) == policy_digest(policy)
        with torch.no_grad():
            torch.testing.assert_close(loaded(s.va, s.progress, s.r_now)[0], policy(s.va, s.progress, s.r_now)[0])
    assert policy_digest(medoid) != policy_digest(TCAEnsemble(medoid.members))   # a rule's episodes are its own
    with pytest.raises(ValueError, match="combine must be one of .*'median'"):
        TCAEnsemble(members, combine="median")
    save_policy(lh1.policy, tmp_path / "single.pt", {})
    assert type(load_policy(tmp_path / "single.pt")[0]) is TCAPolicy   # a single policy's file is as before
    with pytest.raises(ValueError, match="at least 2 members; got 1"):
        TCAEnsemble([lh1.policy])
    other = build_policy(lh1.episodes, lh1.data.reply, embed_plan(lh1.data.reply, lh1.data.objects, lh1.embedder),
                         {**SIZES, "d_model": 16}, seed=0)
    with pytest.raises(ValueError, match=r"member 1 has d_model=16 where member 0 has 32"):
        TCAEnsemble([lh1.policy, other])


def test_an_ensemble_of_one_policy_twice_runs_its_episodes(dagger_runs, lh1):
    from maptca.eval.rollout import evaluate_policy
    from maptca.policy.ensemble import TCAEnsemble

    seeds = [30_000, 30_001]
    alone = evaluate_policy(dagger_runs.full, lh1.spec, seeds, num_envs=2, num_workers=1, progress=False)
    twice = evaluate_policy(TCAEnsemble([dagger_runs.full, copy.deepcopy(dagger_runs.full)]), lh1.spec, seeds,
                            num_envs=2, num_workers=1, progress=False)
    assert (twice.done == alone.done).all() and twice.lengths.tolist() == alone.lengths.tolist()
    np.testing.assert_allclose(twice.returns, alone.returns, rtol=1e-4)


def test_the_ensembles_of_the_best_re_validated_candidates_are_scored_on_the_same_scenes(dagger_runs, lh1,
                                                                                        tmp_path):
    from dataclasses import replace

    from maptca.eval.rollout import evaluate_policy
    from maptca.policy.ensemble import TCAEnsemble
    from maptca.train.dagger import DAggerConfig
    from maptca.train.selection import validate_ensembles

    policies = [lh1.policy, dagger_runs.full, _shifted(dagger_runs.full, 0.05)]
    dagger = replace(dagger_runs.dagger, val_episodes=1, val_seed0=30_000, val_top=3, val_more_episodes=1,
                     val_ensemble_sizes=(2, 3))
    assert "val_ensemble_sizes" not in dagger.training_fields()   # an ensemble retrains nothing
    # two re-validated candidates: the best two (1, then 2) make the pair, and there are too few for three
    (members, ensemble, score), = validate_ensembles(policies, {1: 0.5, 2: 0.4}, lh1.spec, dagger, tmp_path,
                                                     num_workers=1)
    assert members == [1, 2] and isinstance(ensemble, TCAEnsemble)
    by_hand = evaluate_policy(TCAEnsemble([policies[1], policies[2]]), lh1.spec, [30_000, 30_001], num_envs=2,
                              num_workers=1, progress=False).average_pa_success()
    assert score == pytest.approx(by_hand)
    triple = validate_ensembles(policies, {0: 0.2, 1: 0.5, 2: 0.4}, lh1.spec, dagger, tmp_path, num_workers=1)
    assert [m for m, _, _ in triple] == [[1, 2], [1, 2, 0]]
    for sizes, bad in (((2,), "val_top (0"), ((1,), "[1]"), ((2, 2), "[2, 2]"), ((4,), "[4]")):
        with pytest.raises(ValueError, match=re.escape("val_ensemble_sizes must be distinct member counts from 2 "
                                                       "to val_top")) as e:
            DAggerConfig(val_top=0 if bad.startswith("val_top") else 3, val_ensemble_sizes=sizes)
        assert bad in str(e.value)


def test_bc_stage_keeps_an_ensemble_that_validates_above_its_best_candidate_and_dappo_tunes_it(lh1, tmp_path,
                                                                                              monkeypatch):
    from mlflow.tracking import MlflowClient

    from assets_defs.training import _dagger_metadata
    from maptca.eval.cache import policy_digest
    from maptca.policy.ensemble import TCAEnsemble
    from maptca.tracking import Tracker
    from maptca.train import bc_stage, stages
    from maptca.train.dagger import DAggerConfig

    # tiny policies validate alike: the ensemble's real score is lifted here so that the stage keeps it
    real = bc_stage.validate_ensembles
    monkeypatch.setattr(bc_stage, "validate_ensembles",
                        lambda *a, **k: [(m, e, s + 1.0) for m, e, s in real(*a, **k)])
    dagger = DAggerConfig(rounds=1, episodes=1, num_envs=1, val_episodes=1, val_top=2, val_more_episodes=1,
                          val_ensemble_sizes=(2,))
    tracker = Tracker(tmp_path / "mlflow", "maptca/lh1")
    summary = bc_stage.run_bc_stage(lh1.data, SIZES, BCConfig(epochs=2, batch_size=128, threads=1), 0.5,
                                  tmp_path / "bc", tmp_path / "work", tracker, {},
                                  stages.CheckpointEval(1, 10_000, num_envs=1), lh1.embedder, dagger=dagger)
    again = summary["dagger_revalidated"]
    order = sorted(again, key=lambda n: (-again[n], summary["dagger_candidates"].index(n)))
    name = "ensemble of " + " + ".join(order)
    assert summary["dagger_kept"] == name and list(summary["dagger_ensembles"]) == [name]
    assert summary["dagger_ensembles"][name] > max(again.values())
    saved, _ = load_policy(tmp_path / "bc" / stages.POLICY_FILE)
    assert isinstance(saved, TCAEnsemble) and len(saved.members) == 2
    ev = stages.CheckpointEval(1, 10_000, num_envs=1).run(saved, lh1.spec)
    assert summary["eval"]["average_pa_success"] == ev.average_pa_success()   # the check ran the ensemble
    run = MlflowClient(tracking_uri=tracker.uri).get_run(summary["mlflow_run_id"])
    logged = run.data.metrics["dagger/val_ensemble_average_pa_success"]
    assert logged == pytest.approx(summary["dagger_ensembles"][name])
    assert _dagger_metadata(summary)["dagger_ensembles"].data == {name: round(summary["dagger_ensembles"][name], 3)}
    # DA-PPO fine-tunes the ensemble: its warm-up iteration trains every member's critic side only, the next
    # every member's actor too
    before = {k: v.clone() for k, v in saved.state_dict().items()}
    tuned = copy.deepcopy(saved)
    cfg = dataclasses.replace(PPO, num_workers=1)
    warm = {}
    train_dappo(tuned, lh1.spec, lh1.samples, cfg, tmp_path / "ppo.pt", "ens",
                on_iteration_end=lambda i: warm.update({k: v.clone() for k, v in tuned.state_dict().items()})
                if i == 1 else None)
    first = [k for k in _changed(before, warm) if k != "log_std"]
    assert first and all(k.split(".", 2)[2].startswith(CRITIC) for k in first), first
    assert {k.split(".")[1] for k in first if ".lh.critic." in k} == {"0", "1"}
    full = _changed(warm, tuned.state_dict())
    for i in ("0", "1"):
        for group in ACTOR[:-1] + CRITIC:
            assert any(k.startswith(f"members.{i}.{group}") for k in full), (i, group, full)
    assert "log_std" in full and not any(k.endswith(FIXED_BUFFERS) for k in full)
    assert policy_digest(tuned) != policy_digest(saved)


def test_a_carried_push_is_labelled_down_then_toward_where_the_demos_left_the_object_from_the_hand():
    """`fit_carry_strokes` fits only a push of an object its arm grasped (the cup slid along in the hand, not a
    drawer): its resting height from the demos' first frames, its destination from their last, the rotation over
    the step, the hand's grip on it. The label, from where the hand is: down while the object is above the table,
    then toward the destination, at most `CARRY_LEAD` from the hand; `relabel_pushes` writes it on the step's
    frames and the oracle labels the same from the policy env's hands, but not where the hand has lost the
    object."""
    from maptca.sim.plans import PAStep
    from maptca.train.carry import CARRY_LEAD, SET_DOWN_GAP, SLIDE_PRESS, fit_carry_strokes
    from maptca.train.demos import DemoEpisode
    from maptca.train.oracle import KeyposeOracle, relabel_pushes

    T = 12
    steps = [PAStep("left", "grasp", "cup", None), PAStep("left", "push", "cup", "person_zone")]

    def demo(end_x):
        """The cup (VA: 7 + time + 2 clocks) rests at 0.74, is grasped (frames 0-3), set down and slid to x."""
        va = np.zeros((T, 10))
        va[:, 0] = np.concatenate([np.full(6, 0.2), np.linspace(0.2, end_x, 6)])
        va[:, 2] = np.concatenate([[0.74] * 2, [0.84] * 2, [0.80, 0.76], [0.742] * 6])
        progress = np.zeros((T, 2, 3))
        progress[:4, 0, 1] = 1.0
        progress[4:, 1, 1] = 1.0
        action = np.random.default_rng(int(end_x * 100)).normal(size=(T, 20))
        hands = np.stack([va[:, :3] + [0.02, 0.07, 0.01], np.zeros((T, 3))], 1)
        return DemoEpisode(va, progress, np.zeros(T), action, hands=hands)

    demos = [demo(0.30), demo(0.34)]
    strokes = fit_carry_strokes(demos, steps, ["cup"])
    assert list(strokes) == [1]
    stroke = strokes[1]
    assert stroke.rest_z == pytest.approx(0.74) and stroke.closure == 1.0
    np.testing.assert_allclose(stroke.destination, [0.32, 0.0], atol=1e-6)
    np.testing.assert_allclose(stroke.rotation, np.concatenate([d.action[4:, 3:9] for d in demos]).mean(0))
    free = [PAStep("left", "grasp", "obj_a", None), PAStep("left", "push", "cup", None)]
    assert fit_carry_strokes(demos, free, ["cup"]) == {}

    hand = np.array([0.22, 0.07, 0.85])
    va = np.zeros(10)
    va[:3] = [0.2, 0.0, 0.84]                                         # 10 cm up: down, by the lead
    np.testing.assert_allclose(stroke.label(va, hand), hand - [0, 0, CARRY_LEAD], atol=1e-9)
    va[2] = 0.74 + 0.02                                                # nearly down: the rest of the way
    np.testing.assert_allclose(stroke.label(va, hand), hand + [0, 0, SET_DOWN_GAP - 0.02], atol=1e-9)
    va[2] = 0.74 + 0.004                                               # on the table: toward the destination
    np.testing.assert_allclose(stroke.label(va, hand), hand + np.array([1.0, 0, 0]) * CARRY_LEAD, atol=1e-3)
    va[0] = 0.31                                                       # 1 cm short: the rest of the way
    np.testing.assert_allclose(stroke.label(va, hand), hand + [0.01, 0, SLIDE_PRESS - 0.004], atol=1e-9)

    (out,) = relabel_pushes(demos[:1], steps, strokes)
    for t in range(T):
        want = stroke.action(demos[0].va[t], demos[0].hands[t, 0]) if t >= 4 else demos[0].action[t, :10]
        np.testing.assert_allclose(out.action[t, :10], want)
        np.testing.assert_array_equal(out.action[t, 10:], demos[0].action[t, 10:])
    np.testing.assert_allclose(stroke.grip, [0.02, 0.07, 0.01], atol=1e-9)
    oracle = KeyposeOracle.fit(demos, steps, ["cup"], strokes=strokes)
    assert oracle.identity == "1:push~trajectory~carry"
    progress = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    held = va[:3] + stroke.grip + [0.0, 0.02, 0.0]                     # 2 cm off the demos' grip: still carried
    hands = np.stack([held, np.zeros(3)])
    label = oracle.label(va, progress, {}, hands=hands)
    np.testing.assert_allclose(label[:10], np.concatenate([stroke.label(va, held), stroke.rotation, [1.0]]))
    assert np.isnan(label[10:]).all()
    hands[0] += [0.0, 0.02, 0.0]                                        # 4 cm off: dropped, nothing to push
    assert stroke.action(va, hands[0]) is None and oracle.label(va, progress, {}, hands=hands) is None
