"""Positive and negative cases of every PA predicate (the ground truth of all success tables)."""

import mujoco
import numpy as np
import pytest

from maptca.sim.env import DRAWER_START, BimanualEnv, EnvConfig, Randomization
from maptca.teleop.scripted import run_pa

STILL = Randomization(enabled=False)


def _env(task, **kw):
    env = BimanualEnv(EnvConfig(task=task, action_mode="task", randomization=STILL, **kw))
    env.reset(seed=0)
    return env


def _place(env, body, pos, quat=(1, 0, 0, 0), settle=300):
    adr = env.h.free_qpos[body]
    env.data.qpos[adr:adr + 3] = pos
    env.data.qpos[adr + 3:adr + 7] = quat
    env.data.qvel[env.h.free_dof[body]:env.h.free_dof[body] + 6] = 0
    mujoco.mj_forward(env.model, env.data)
    for _ in range(settle):
        mujoco.mj_step(env.model, env.data)
    env.pred.refresh()


@pytest.fixture(scope="module")
def lifted():
    """LH#1 after the right arm grasped and lifted its fruit with the scripted operator."""
    env = _env("lh1")
    ep = run_pa(env, "lift", "right")
    env.pred.refresh()
    return env, ep


def test_grasp_lift_and_hold_are_true_for_an_object_held_by_thumb_and_finger_and_lifted(lifted):
    env, ep = lifted
    assert ep.pa_results == {"right/grasp/obj_b": True, "right/lift/obj_b": True}
    p = env.pred
    assert p.held("right", "obj_b") and p.grasp("right", "obj_b") and p.lift("right", "obj_b")
    assert p.hold("right", "obj_b")
    # the other arm holds nothing
    assert not p.grasp("left", "obj_b") and not p.held("left", "obj_a")


def test_nothing_is_grasped_lifted_held_or_moved_at_rest():
    env = _env("lh1")
    env.pred.refresh()
    for arm, body in (("left", "obj_a"), ("right", "obj_b")):
        assert not env.pred.grasp(arm, body)
        assert not env.pred.lift(arm, body)
        assert not env.pred.hold(arm, body)
        assert not env.pred.move(arm, body, "bowl")
        assert not env.pred.release(arm, body, "bowl")


def test_a_floating_object_over_the_bowl_is_not_grasped_lifted_or_moved():
    env = _env("lh1")
    bowl = env.pred.pos("bowl")
    adr = env.h.free_qpos["obj_a"]
    env.data.qpos[adr:adr + 3] = bowl + [0, 0, 0.2]
    mujoco.mj_forward(env.model, env.data)
    env.pred.refresh()
    assert env.pred.rise("obj_a") > 0.1
    assert not env.pred.grasp("left", "obj_a") and not env.pred.lift("left", "obj_a")
    assert not env.pred.move("left", "obj_a", "bowl")


def test_touching_without_thumb_is_not_a_grasp():
    env = _env("lh1")
    # press the right palm down on the fruit: contact, but no thumb-and-finger hold, no lift
    fruit = env.pred.pos("obj_b").copy()
    env.layer.set_synergy("right", np.array([0.0, 1.0]), np.stack([env.layer.synergy["right"][1][0]] * 2))
    for _ in range(30):
        cmd = np.zeros(14)
        cmd[7:10] = (fruit + [0, 0, 0.06]) - env.layer.pos["right"]
        env.step(cmd)
    env.pred.refresh()
    assert not env.pred.grasp("right", "obj_b")
    assert not env.pred.held("right", "obj_b")


def test_release_is_true_only_for_an_object_at_rest_inside_the_target():
    env = _env("lh1")
    bowl = env.pred.pos("bowl")
    _place(env, "obj_a", bowl + [0.0, 0.0, 0.04])
    assert env.pred.release("left", "obj_a", "bowl")
    _place(env, "obj_b", bowl + [0.0, -0.2, 0.04])   # on the table beside the bowl
    assert not env.pred.release("right", "obj_b", "bowl")


def test_pull_and_push_of_the_drawer_follow_its_opening():
    env = _env("lh2")
    assert env.pred.drawer_opening() == pytest.approx(DRAWER_START, abs=1e-3)
    assert env.pred.pull("left", "drawer") and not env.pred.push("right", "drawer")
    env.data.qpos[env.h.drawer_qpos] = 0.0
    mujoco.mj_forward(env.model, env.data)
    assert env.pred.push("right", "drawer")
    assert not env.pred.pull("left", "drawer")


def test_push_into_a_zone_needs_the_object_there_upright_and_on_the_table():
    env = _env("lh4")
    assert not env.pred.push("left", "tray", "serve_zone")
    zone = env.pred.region("serve_zone").centre
    _place(env, "tray", [zone[0], zone[1], env.pred.pos("tray")[2]])
    assert env.pred.push("left", "tray", "serve_zone")
    env3 = _env("lh3")
    person = env3.pred.region("person_zone").centre
    z = env3.pred.pos("cup")[2]
    _place(env3, "cup", [person[0], person[1], z])
    assert env3.pred.push("left", "cup", "person_zone")
    s = np.sqrt(0.5)
    _place(env3, "cup", [person[0], person[1], env3.h.table_z + 0.035], quat=(s, s, 0, 0))   # lying on its side
    assert not env3.pred.push("left", "cup", "person_zone")


def test_tilt_needs_the_pour_geometry_and_the_kettle_held():
    env = _env("lh3")
    env.pred.refresh()
    assert not env.pred.pouring() and not env.pred.tilt("right", "kettle", "cup")
    # float the kettle tilted 60 deg about x with its spout tip above the cup: pour geometry, but not held
    ang = np.deg2rad(-60)
    quat = np.array([np.cos(ang / 2), np.sin(ang / 2), 0, 0])
    adr = env.h.free_qpos["kettle"]
    env.data.qpos[adr + 3:adr + 7] = quat
    mujoco.mj_forward(env.model, env.data)
    tip = env.data.site_xpos[env.h.site_id["kettle_spout_tip"]]
    mouth = env.data.site_xpos[env.h.site_id["cup_mouth"]]
    env.data.qpos[adr:adr + 3] += np.array([mouth[0] - tip[0], mouth[1] - tip[1], mouth[2] + 0.05 - tip[2]])
    mujoco.mj_forward(env.model, env.data)
    env.pred.refresh()
    assert env.pred.pouring()
    assert not env.pred.tilt("right", "kettle", "cup")   # nobody holds it


def test_unknown_names_raise_clear_errors():
    env = _env("lh1")
    with pytest.raises(ValueError, match="unknown primitive action 'wave'"):
        env.pred.check("wave", "left", "obj_a", None)
    with pytest.raises(ValueError, match="unknown object 'kettle' in this scene"):
        env.pred.grasp("left", "kettle")
    with pytest.raises(ValueError, match="unknown target 'sink'"):
        env.pred.region("sink")


def test_tilt_is_true_for_the_operators_pour_over_the_held_cup():
    env = BimanualEnv(EnvConfig(task="lh3", action_mode="task"))
    env.reset(seed=1000)
    from maptca.sim.plans import reference_plan
    from maptca.teleop.scripted import ScriptedOperator

    plan = reference_plan("lh3")
    upto = [s for s in plan if s.key != "right/hold/kettle" and s.key != "left/push/cup"]
    ep = ScriptedOperator(env).run_steps(tuple(upto))
    assert ep.pa_results["right/tilt/kettle"], ep.pa_results
    assert env.pred.held("right", "kettle") and env.pred.pouring()


def test_bearing_on_counts_resting_contacts_and_touching_anything_but_ignores_the_allowed_geoms(lifted):
    env, _ = lifted
    p, h = env.pred, env.h
    hand, fruit = h.hand_geoms["right"], h.body_geoms["obj_b"]
    # held up in the air: the fruit touches the hand and nothing else, and the hand bears on nothing
    assert p.touching(hand, fruit)
    assert not p.touching_anything_but(fruit, hand)
    assert p.touching_anything_but(fruit, np.array([], dtype=int))
    assert not p.bearing_on(h.thumb_geoms["right"], h.body_geoms["bowl"])
    # the other fruit lies in the bowl (left at rest in it): its contact with the bowl is a resting one
    other = _env("lh1")
    _place(other, "obj_a", other.pred.region("bowl").centre + np.array([0, 0, 0.06]))
    assert other.pred.bearing_on(other.h.body_geoms["obj_a"], other.h.body_geoms["bowl"])
    assert not other.pred.touching_anything_but(other.h.body_geoms["obj_a"], other.h.body_geoms["bowl"])
    assert not other.pred.bearing_on(other.h.body_geoms["obj_a"], other.h.thumb_geoms["left"])
