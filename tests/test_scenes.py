"""Robot model and task scenes: they compile, have the 44 actuators, rest still, and match the generator."""

import mujoco
import numpy as np
import pytest

from maptca.sim.env import BimanualEnv, EnvConfig, Randomization
from maptca.sim.handles import SceneHandles
from maptca.sim.robot import JOINT_NAMES, NUM_ACTUATORS, home_qpos
from maptca.sim.scene import compile_scene, models_dir
from maptca.sim.tasks import VARIANTS, variant
from robot_models import generate


def test_committed_mjcf_matches_the_generator():
    for name, text in generate.all_files().items():
        assert (models_dir() / name).read_text() == text, f"{name} is stale: run python -m robot_models.generate"


def test_robot_alone_has_44_position_actuators_in_the_documented_order():
    m = mujoco.MjModel.from_xml_path(str(models_dir() / "ur3_allegro_bimanual.xml"))
    assert m.nu == NUM_ACTUATORS == 44
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(m.nu)]
    assert tuple(names) == JOINT_NAMES
    assert np.all(m.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE)   # position servos


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_every_scene_variant_compiles_with_44_actuators_and_no_robot_contacts_at_home(name):
    task, objects = variant(name)
    m = compile_scene(task, objects)
    assert m.nu == 44
    d = mujoco.MjData(m)
    h = SceneHandles.from_model(m)
    d.qpos[h.robot.qpos] = home_qpos()
    mujoco.mj_forward(m, d)
    robot = set(h.robot_geoms["left"].tolist()) | set(h.robot_geoms["right"].tolist())
    touching_robot = [(c.geom1, c.geom2) for c in d.contact[:d.ncon] if c.geom1 in robot or c.geom2 in robot]
    assert touching_robot == []


def test_hands_and_arms_collide_across_sides_but_not_within_a_side():
    m = compile_scene("lh1")
    h = SceneHandles.from_model(m)
    def collide(g1, g2):
        return bool((m.geom_contype[g1] & m.geom_conaffinity[g2]) or (m.geom_contype[g2] & m.geom_conaffinity[g1]))
    left_palm = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "left_palm")
    right_palm = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "right_palm")
    right_forearm = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "right_link3")
    left_thumb = h.thumb_geoms["left"][0]
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table_top")
    obj = h.body_geoms["obj_a"][0]
    assert collide(left_palm, right_palm)          # hand-hand
    assert collide(left_palm, right_forearm)       # hand-other-arm
    assert collide(left_thumb, obj) and collide(left_palm, table)   # hand-object, hand-table
    assert not collide(left_palm, left_thumb)      # no self-contacts within one side


@pytest.mark.parametrize("task", ["lh1", "lh2", "lh3", "lh4"])
def test_scene_rests_two_seconds_at_home_without_drift(task):
    env = BimanualEnv(EnvConfig(task=task, randomization=Randomization(enabled=False)))
    obs, _ = env.reset(seed=0)
    hold = env.data.ctrl[env.h.robot.actuator].copy()
    for _ in range(int(2.0 / env.config.control_dt)):
        obs2, *_ = env.step(hold)
    q0, q1 = obs["state"][:44], obs2["state"][:44]
    assert np.all(np.isfinite(obs2["state"])) and np.all(np.isfinite(obs2["environment_state"]))
    assert np.abs(q1 - q0).max() < 2e-3
    assert np.abs(obs2["state"][44:]).max() < 1e-2
    p0 = obs["environment_state"].reshape(-1, 7)[:, :3]
    p1 = obs2["environment_state"].reshape(-1, 7)[:, :3]
    assert np.abs(p1 - p0).max() < 2e-3
