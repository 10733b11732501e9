"""Keyboard teleoperation in MuJoCo's passive viewer: keys move the selected arm's hand in task space.

Bindings (world frame, for the selected arm; each key event is one increment, held keys repeat):

    W / S   +x / -x          I / K  (Up / Down)      +rx / -rx
    A / D   +y / -y          J / L  (Left / Right)   +ry / -ry
    R / F   +z / -z          U / O                   +rz / -rz
    SPACE   toggle hand closure (open <-> closed)
    TAB     switch arm (left <-> right)
    ENTER   end the episode (closing the window does too)

The device produces the 14-number command of `maptca.sim.task_space` (per arm, left then right: dx, dy, dz,
drx, dry, drz, closure). `KeyboardDevice` is the pure key -> command mapping (no display needed, unit
tested); `run_keyboard_teleop` is the viewer loop. The viewer keeps its own bindings too (SPACE also pauses
its clock, TAB also hides its left panel, BACKSPACE resets the simulation): harmless here, since this loop
steps the physics itself, but avoid BACKSPACE.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from typing import Any, Callable

import numpy as np

from maptca.sim.robot import ARMS, check_arm
from maptca.sim.task_space import CMD_DIM, CMD_PER_ARM

# GLFW key codes, as MuJoCo's viewer passes them to key_callback (letters are their upper-case ASCII code)
KEY_SPACE, KEY_ENTER, KEY_TAB = 32, 257, 258
KEY_RIGHT, KEY_LEFT, KEY_DOWN, KEY_UP = 262, 263, 264, 265

# key -> (index in the arm's 7 command numbers, sign, "pos" or "rot")
_MOTION: dict[int, tuple[int, float, str]] = {
    ord("W"): (0, +1, "pos"), ord("S"): (0, -1, "pos"),
    ord("A"): (1, +1, "pos"), ord("D"): (1, -1, "pos"),
    ord("R"): (2, +1, "pos"), ord("F"): (2, -1, "pos"),
    ord("I"): (3, +1, "rot"), ord("K"): (3, -1, "rot"),
    ord("J"): (4, +1, "rot"), ord("L"): (4, -1, "rot"),
    ord("U"): (5, +1, "rot"), ord("O"): (5, -1, "rot"),
    KEY_UP: (3, +1, "rot"), KEY_DOWN: (3, -1, "rot"),
    KEY_LEFT: (4, +1, "rot"), KEY_RIGHT: (4, -1, "rot"),
}

HELP = __doc__.split("\n\n")[1]


class KeyboardDevice:
    """Key events in, task-space commands out. Thread-safe: the viewer calls `on_key` from its own thread.

    Args:
        arm: the arm selected at the start.
        pos_step: metres per key event.
        rot_step: radians per key event.
    """

    def __init__(self, arm: str = "right", pos_step: float = 0.01, rot_step: float = 0.05):
        check_arm(arm)
        self.arm = arm
        self.pos_step, self.rot_step = float(pos_step), float(rot_step)
        self.closure = {a: 0.0 for a in ARMS}
        self.done = False
        self._pending = np.zeros(CMD_DIM)
        self._lock = threading.Lock()

    def on_key(self, keycode: int | str) -> bool:
        """Handles one key event (a GLFW key code, or a one-character string); False if the key is unbound."""
        if isinstance(keycode, str):
            if len(keycode) != 1:
                return False
            keycode = ord(keycode.upper())
        elif ord("a") <= keycode <= ord("z"):
            keycode -= 32
        with self._lock:
            if keycode in _MOTION:
                i, sign, kind = _MOTION[keycode]
                step = self.pos_step if kind == "pos" else self.rot_step
                self._pending[ARMS.index(self.arm) * CMD_PER_ARM + i] += sign * step
            elif keycode == KEY_SPACE:
                self.closure[self.arm] = 0.0 if self.closure[self.arm] >= 0.5 else 1.0
            elif keycode == KEY_TAB:
                self.arm = ARMS[1 - ARMS.index(self.arm)]
            elif keycode == KEY_ENTER:
                self.done = True
            else:
                return False
        return True

    def command(self) -> np.ndarray:
        """The (14,) command for the next control step: the deltas since the last call, and each closure."""
        with self._lock:
            cmd = self._pending.copy()
            self._pending[:] = 0.0
            for k, a in enumerate(ARMS):
                cmd[k * CMD_PER_ARM + 6] = self.closure[a]
        return cmd

    def status(self) -> str:
        return f"arm={self.arm} closure(left={self.closure['left']:.0f}, right={self.closure['right']:.0f})"


def check_display() -> None:
    """Raises RuntimeError when no interactive display is available for the viewer."""
    gl = os.environ.get("MUJOCO_GL", "").lower()
    if gl in ("egl", "osmesa"):
        raise RuntimeError(f"MUJOCO_GL={gl} selects headless rendering, but keyboard teleoperation needs an "
                           "interactive window: unset MUJOCO_GL (or set it to glfw), or use --device scripted")
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise RuntimeError("no display for the MuJoCo viewer (DISPLAY and WAYLAND_DISPLAY are unset): run on a "
                           "desktop, forward X (ssh -X), or use --device scripted")


def run_keyboard_teleop(env, recorder: list | Callable[[dict], Any] | None = None, *,
                        device: KeyboardDevice | None = None, arm: str = "right", seed: int | None = None,
                        max_steps: int | None = None, realtime: bool = True) -> list[dict]:
    """Teleoperates `env` (``action_mode="task"``) from the keyboard in MuJoCo's passive viewer.

    Resets the env (with `seed`), then every control period (``env.config.control_dt``) applies the device's
    command and records one frame: ``state`` and ``environment_state`` (the observation the command was
    given on), ``action`` (the 44 joint targets applied, ``env.layer.joints``), ``command`` (14,).
    Ends on ENTER, when the window closes, when the env terminates or truncates, or after `max_steps`.

    Args:
        recorder: also receives each frame: a list (appended to) or a callable.
    Returns:
        The frames, a list of dicts.
    """
    if env.config.action_mode != "task":
        raise ValueError(f"keyboard teleoperation needs an env with action_mode='task'; got "
                         f"{env.config.action_mode!r}")
    check_display()
    import mujoco.viewer

    device = device or KeyboardDevice(arm=arm)
    obs, _ = env.reset(seed=seed)
    try:
        viewer = mujoco.viewer.launch_passive(env.model, env.data, key_callback=device.on_key)
    except Exception as e:  # noqa: BLE001 - GLFW/OpenGL failures come in many types
        raise RuntimeError(f"could not open the MuJoCo viewer ({type(e).__name__}: {e}); a display with "
                           "OpenGL is needed (on macOS run under mjpython), or use --device scripted") from e
    print(HELP, flush=True)
    frames: list[dict] = []
    dt = env.config.control_dt
    try:
        next_t = time.perf_counter()
        while viewer.is_running() and not device.done and (max_steps is None or len(frames) < max_steps):
            cmd = device.command()
            with viewer.lock():
                new_obs, _, terminated, truncated, _ = env.step(cmd)
            frame = {"state": obs["state"].copy(), "environment_state": obs["environment_state"].copy(),
                     "action": env.layer.joints.copy(), "command": cmd}
            frames.append(frame)
            if recorder is not None:
                recorder.append(frame) if hasattr(recorder, "append") else recorder(frame)
            obs = new_obs
            viewer.sync()
            if terminated or truncated:
                break
            if realtime:
                next_t += dt
                time.sleep(max(0.0, next_t - time.perf_counter()))
    finally:
        viewer.close()
    return frames
