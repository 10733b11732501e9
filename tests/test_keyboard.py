"""KeyboardDevice's key -> task-space command mapping, the display check, and the CLI's argument errors."""

import subprocess
import sys

import numpy as np
import pytest

from maptca.teleop.keyboard import (KEY_DOWN, KEY_ENTER, KEY_LEFT, KEY_RIGHT, KEY_SPACE, KEY_TAB, KEY_UP,
                                    KeyboardDevice, check_display, run_keyboard_teleop)

LEFT, RIGHT = 0, 7   # offsets of each arm's 7 numbers in the 14-number command

EXPECTED = {   # key -> (index within the arm's block, sign, position or rotation step)
    "W": (0, 1, "p"), "S": (0, -1, "p"), "A": (1, 1, "p"), "D": (1, -1, "p"), "R": (2, 1, "p"), "F": (2, -1, "p"),
    "I": (3, 1, "r"), "K": (3, -1, "r"), "J": (4, 1, "r"), "L": (4, -1, "r"), "U": (5, 1, "r"), "O": (5, -1, "r"),
}


@pytest.mark.parametrize("key", sorted(EXPECTED))
def test_motion_keys_move_the_selected_arm(key):
    dev = KeyboardDevice(arm="right", pos_step=0.01, rot_step=0.05)
    assert dev.on_key(ord(key))
    cmd = dev.command()
    i, sign, kind = EXPECTED[key]
    expected = np.zeros(14)
    expected[RIGHT + i] = sign * (0.01 if kind == "p" else 0.05)
    np.testing.assert_allclose(cmd, expected)
    np.testing.assert_allclose(dev.command(), 0.0)   # deltas are consumed; nothing pending


def test_arrow_keys_alias_rotation_keys():
    for arrow, letter in ((KEY_UP, "I"), (KEY_DOWN, "K"), (KEY_LEFT, "J"), (KEY_RIGHT, "L")):
        a, b = KeyboardDevice(), KeyboardDevice()
        a.on_key(arrow)
        b.on_key(ord(letter))
        np.testing.assert_allclose(a.command(), b.command())


def test_lower_case_and_string_keys_and_accumulation():
    dev = KeyboardDevice(arm="left", pos_step=0.02)
    dev.on_key(ord("w"))
    dev.on_key("w")
    dev.on_key(ord("A"))
    cmd = dev.command()
    np.testing.assert_allclose(cmd[LEFT:LEFT + 3], [0.04, 0.02, 0.0])
    np.testing.assert_allclose(cmd[RIGHT:], 0.0)


def test_tab_switches_arm():
    dev = KeyboardDevice(arm="right")
    assert dev.on_key(KEY_TAB) and dev.arm == "left"
    dev.on_key(ord("R"))
    cmd = dev.command()
    assert cmd[LEFT + 2] > 0 and cmd[RIGHT + 2] == 0
    dev.on_key(KEY_TAB)
    assert dev.arm == "right"


def test_space_toggles_closure_of_the_selected_arm_and_it_persists():
    dev = KeyboardDevice(arm="right")
    assert dev.command()[RIGHT + 6] == 0.0
    dev.on_key(KEY_SPACE)
    for _ in range(2):   # closure is a state, not a one-step delta
        cmd = dev.command()
        assert cmd[RIGHT + 6] == 1.0 and cmd[LEFT + 6] == 0.0
    dev.on_key(KEY_TAB)
    dev.on_key(KEY_SPACE)
    cmd = dev.command()
    assert cmd[LEFT + 6] == 1.0 and cmd[RIGHT + 6] == 1.0
    dev.on_key(KEY_SPACE)
    assert dev.command()[LEFT + 6] == 0.0


def test_unknown_keys_do_nothing():
    dev = KeyboardDevice(arm="right")
    before = (dev.arm, dict(dev.closure), dev.done)
    for key in (ord("Z"), ord("1"), 0, 290, "ab", ""):
        assert not dev.on_key(key)
    assert (dev.arm, dict(dev.closure), dev.done) == before
    np.testing.assert_array_equal(dev.command(), np.zeros(14))


def test_enter_ends_and_bad_arm_is_refused():
    dev = KeyboardDevice()
    dev.on_key(KEY_ENTER)
    assert dev.done
    with pytest.raises(ValueError, match="valid arms"):
        KeyboardDevice(arm="middle")


def test_no_display_is_a_clear_runtime_error(monkeypatch):
    from maptca.sim.env import BimanualEnv, EnvConfig

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("MUJOCO_GL", "egl")
    with pytest.raises(RuntimeError, match="MUJOCO_GL=egl"):
        check_display()
    env = BimanualEnv(EnvConfig(task="lh1", action_mode="task"))
    with pytest.raises(RuntimeError, match="display|MUJOCO_GL"):
        run_keyboard_teleop(env)
    with pytest.raises(ValueError, match="action_mode='task'"):
        run_keyboard_teleop(BimanualEnv(EnvConfig(task="lh1")))


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "maptca.cli", *args], capture_output=True, text=True, timeout=60)


def test_cli_unknown_task_lists_valid_tasks():
    r = _cli("teleop", "--task", "nope", "--pa", "grasp", "--arm", "right")
    assert r.returncode != 0
    for t in ("lh1", "lh2", "lh3", "lh4"):
        assert t in r.stderr
    assert "nope" in r.stderr


def test_cli_unknown_arm_and_pa_list_valid_choices():
    r = _cli("teleop", "--task", "lh1", "--pa", "grasp", "--arm", "middle")
    assert r.returncode != 0 and "left" in r.stderr and "right" in r.stderr
    r = _cli("teleop", "--task", "lh1", "--pa", "juggle")
    assert r.returncode != 0 and "grasp" in r.stderr and "tilt" in r.stderr


def test_cli_sim_info_prints_sizes_and_env_d(capsys):
    import json

    from maptca.cli import main

    assert main(["sim-info", "--task", "lh1"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["nu"] == 44 and info["nq"] > 44
    assert info["env_d"]["task"] == "lh1" and len(info["env_d"]["objects"]) == 2


def test_save_frames_round_trip(tmp_path):
    from maptca.cli import save_frames

    frames = [{"state": np.full(88, t), "command": np.zeros(14), "pa_success": {"x": True}} for t in range(3)]
    path = save_frames(tmp_path / "ep.npz", frames, task="lh1", success=True, body=None)
    z = np.load(path)
    assert z["state"].shape == (3, 88) and z["command"].shape == (3, 14)
    assert "pa_success" not in z.files   # non-numeric keys are left out
    assert str(z["meta_task"]) == "lh1" and bool(z["meta_success"]) and str(z["meta_body"]) == ""
