"""The scripted operator performs whole LH tasks through the task-space layer and records them."""

import numpy as np
import pytest

from maptca.sim.env import BimanualEnv, EnvConfig
from maptca.sim.plans import PAStep
from maptca.sim.robot import ARMS
from maptca.sim.task_space import CMD_PER_ARM
from maptca.teleop.scripted import ScriptedOperator, run_pa


def test_scripted_operator_completes_a_full_lh1_episode_for_a_fixed_seed():
    env = BimanualEnv(EnvConfig(task="lh1", action_mode="task"))
    env.reset(seed=0)
    ep = ScriptedOperator(env).run_task()
    assert ep.success, ep.pa_results
    assert len(ep.pa_results) == 8
    # the env's own in-order bookkeeping agrees: every reference step latched
    assert all(env.pa_done.values())
    # the recording: one frame per control step, with the 44 targets and the 14-number command
    f = ep.frames[-1]
    assert f["state"].shape == (88,) and f["action"].shape == (44,) and f["command"].shape == (14,)
    assert len(ep.frames) == env.steps
    # both fruits are in the bowl
    bowl = env.pred.region("bowl")
    assert bowl.contains(env.pred.pos("obj_a")) and bowl.contains(env.pred.pos("obj_b"))


def test_operator_requires_the_task_space_env_and_valid_pa_names():
    with pytest.raises(ValueError, match="action_mode='task'"):
        ScriptedOperator(BimanualEnv(EnvConfig(task="lh1")))
    env = BimanualEnv(EnvConfig(task="lh1", action_mode="task"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="'tilt' is not part of task 'lh1'.*valid"):
        run_pa(env, "tilt", "left")
    with pytest.raises(ValueError, match="unknown arm 'middle'"):
        run_pa(env, "grasp", "middle")


def test_scripted_operator_pulls_the_closed_drawer_open_with_either_arm():
    for arm in ("left", "right"):
        env = BimanualEnv(EnvConfig(task="lh2", action_mode="task", drawer_start=0.0))
        env.reset(seed=0)
        assert env.pred.drawer_opening() < 0.01
        ep = run_pa(env, "pull", arm)
        assert ep.pa_results == {f"{arm}/pull/drawer": True}
        assert env.pred.drawer_opening() >= 0.10


@pytest.mark.parametrize("arm, body, seed", [("left", "cup", 0), ("left", "cup", 3), ("right", "kettle", 0)])
def test_the_thumb_clears_a_handle_while_the_hand_comes_down(arm, body, seed):
    # With the thumb where a free bar's waits, its middle link struck the handle on the way down in every
    # scripted grasp, tilting the cup by 23-27 degrees before the fingers closed (HANDLES).
    env = BimanualEnv(EnvConfig(task="lh3", action_mode="task"))
    env.reset(seed=seed)
    site = env.h.site_id[f"{arm}_grasp"]
    op = ScriptedOperator(env, frame_extras=lambda: {"touch": env.pred.touched_by(arm, body),
                                                     "site_z": float(env.data.site_xpos[site][2])})
    ep = op.run_steps((PAStep(arm, "grasp", body), PAStep(arm, "lift", body)))
    assert ep.success, ep.pa_results
    closure = np.array([f["command"][ARMS.index(arm) * CMD_PER_ARM + 6] for f in ep.frames])
    touch = np.array([f["touch"] for f in ep.frames])
    site_z = np.array([f["site_z"] for f in ep.frames])
    placed = np.flatnonzero(closure >= 1 / 3 - 1e-9)[0]   # the thumb is placed; the descent follows
    wrap = np.flatnonzero(closure > 1 / 3 + 1e-6)[0]       # the fingers start to wrap at the bottom
    coming_down = np.flatnonzero(site_z[:wrap] > site_z[wrap] + 0.01)   # over a centimetre above the bottom
    assert (coming_down >= placed).sum() > 5               # the descent with the thumb placed is under test
    assert not touch[coming_down].any(), coming_down[touch[coming_down]]
    assert touch[wrap:].any()                              # the contact check sees the grasp itself
