import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def smoke_dpa(tmp_path_factory):
    """One recording round (every session once), written with the asset's code; the demos kept for comparison.
    Shared by the dataset, retrieval and planner tests."""
    from maptca.data.collect import collect_demos, recording_jobs
    from maptca.data.dpa import write_dpa

    root = tmp_path_factory.mktemp("dpa") / "maptca" / "dpa"
    demos = list(collect_demos(recording_jobs(1, seed=3), workers=2, progress=False))
    summary = write_dpa(iter(demos), root, "maptca/dpa", fps=25, config={"rounds": 1})
    return root, demos, summary


@pytest.fixture(scope="session")
def rag(smoke_dpa):
    """(embedder, D_RAG index) built from the smoke DPA."""
    from maptca.rag.database import RagIndex, build_entries
    from maptca.rag.embedder import Embedder

    embedder = Embedder()
    return embedder, RagIndex.build(build_entries(smoke_dpa[0]), embedder)



@pytest.fixture(scope="session")
def task_data(smoke_dpa, rag, tmp_path_factory):
    """A builder of one seen task's training inputs: ``task_data(partition, sizes)`` -> a real smoke LH_demo
    dataset of the task (two successful synthesized demos of a composer plan), its plan, and a freshly built
    policy of `sizes` (for the training tests' module fixtures). With ``scripted``, the demos are the scripted
    operator's instead of retargeted from the smoke DPA: its one recording round retargets lh2's second arm
    too poorly for a whole demo (none in 20 seeds), and the tests that need lh2 are not about retargeting."""
    from types import SimpleNamespace

    import torch

    from maptca.planner.backends import BackendConfig
    from maptca.planner.demo import DPASource, record_demo, synthesize
    from maptca.planner.lh_demo_io import write_lh_demos
    from maptca.planner.planner import plan_request
    from maptca.sim.nominal import planning_scene
    from maptca.sim.tasks import TASKS, variant
    from maptca.teleop.scripted import ScriptedOperator
    from maptca.train.build import build_policy, embed_plan
    from maptca.train.demos import load_lh_demo, to_samples
    from maptca.train.stages import TaskData, demo_horizon

    embedder, index = rag
    made = {}   # (partition, scripted) -> (TaskData, episodes, plan embeddings): made once a session

    def inputs(partition: str, scripted: bool):
        task, objects = variant(partition)
        reply = plan_request(TASKS[task].request, task, objects, index, embedder, BackendConfig()).reply
        source = DPASource.load(smoke_dpa[0])
        demos = []
        for seed in range(11, 21):
            demos.append(record_demo(task, objects, reply, seed, lambda env, rng: ScriptedOperator(env)) if scripted
                         else synthesize(task, objects, reply, source, seed=seed))
            if sum(d.success for d in demos) == 2:
                break
        assert sum(d.success for d in demos) == 2, [d.pa_results for d in demos]
        env = planning_scene(task, objects)
        bodies = list(env.h.task_bodies)
        env.close()
        root = write_lh_demos(demos, tmp_path_factory.mktemp("lh_demo") / "maptca" / f"lh_demo_{partition}",
                              f"maptca/lh_demo_{partition}", fps=25, request=TASKS[task].request, bodies=bodies,
                              meta={"task": task, "objects": list(objects), "success_rate": 2 / len(demos),
                                    "tries": len(demos)})
        data = TaskData(partition, task, tuple(objects), reply, root, demo_horizon(root, 1.0))
        return data, load_lh_demo(root, task, data.horizon, data.pa_steps), embed_plan(reply, objects, embedder)

    def build(partition: str, sizes: dict, scripted: bool = False):
        if (partition, scripted) not in made:
            made[partition, scripted] = inputs(partition, scripted)
        data, episodes, embeddings = made[partition, scripted]
        torch.manual_seed(0)
        policy = build_policy(episodes, data.reply, embeddings, sizes)
        S, W = policy.config.max_plan_steps, policy.config.window
        return SimpleNamespace(data=data, episodes=episodes, policy=policy, samples=to_samples(episodes, W, S),
                               spec=data.env_spec(S), embedder=embedder)

    return build
