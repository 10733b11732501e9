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
