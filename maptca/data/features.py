"""LeRobot feature keys and the feature spec of the DPA dataset (keys are constants, never retyped)."""

from __future__ import annotations

from maptca.sim.robot import ARMS, JOINT_NAMES

OBS_STATE = "observation.state"
OBS_ENV_STATE = "observation.environment_state"
OBS_IMAGE = "observation.images.front"
ACTION = "action"
ACTION_TASK_SPACE = "action.task_space"
REWARD = "next.reward"
DONE = "next.done"

POSE_NAMES = ("x", "y", "z", "qw", "qx", "qy", "qz")
TASK_SPACE_NAMES = tuple(f"{arm}.{c}" for arm in ARMS for c in ("dx", "dy", "dz", "rx", "ry", "rz", "closure"))
STATE_NAMES = tuple(f"{j}.pos" for j in JOINT_NAMES) + tuple(f"{j}.vel" for j in JOINT_NAMES)
ENV_STATE_NAMES = tuple(f"object.{n}" for n in POSE_NAMES) + tuple(f"target.{n}" for n in POSE_NAMES)

# the numeric per-frame features (everything lerobot computes stats for, besides its own index columns)
NUMERIC = (OBS_STATE, OBS_ENV_STATE, ACTION, ACTION_TASK_SPACE, REWARD, DONE)


def dpa_features(image_shape: tuple[int, int, int] | None = None) -> dict[str, dict]:
    """The lerobot ``features`` of the DPA; `image_shape` (H, W, 3) adds the camera stream."""
    features = {
        OBS_STATE: {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)},
        OBS_ENV_STATE: {"dtype": "float32", "shape": (len(ENV_STATE_NAMES),), "names": list(ENV_STATE_NAMES)},
        ACTION: {"dtype": "float32", "shape": (len(JOINT_NAMES),), "names": list(JOINT_NAMES)},
        ACTION_TASK_SPACE: {"dtype": "float32", "shape": (len(TASK_SPACE_NAMES),), "names": list(TASK_SPACE_NAMES)},
        REWARD: {"dtype": "float32", "shape": (1,), "names": None},
        DONE: {"dtype": "bool", "shape": (1,), "names": None},
    }
    if image_shape is not None:
        features[OBS_IMAGE] = {"dtype": "image", "shape": tuple(image_shape), "names": ["height", "width", "channels"]}
    return features
