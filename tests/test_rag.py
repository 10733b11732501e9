"""Bi-RAG: entries from the DPA, retrieval of paraphrased requests (eq. 1), storage round trip."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from maptca.rag.database import RagIndex, mask_entities, split_request
from maptca.sim.tasks import PRIMITIVE_ACTIONS, TASKS

REQUESTS = Path(__file__).resolve().parents[1] / "benchmarks" / "data" / "retrieval_requests.json"


def test_entries_join_three_affordances(rag):
    _, index = rag
    assert set(index.entries) == set(PRIMITIVE_ACTIONS)
    grasp = index.entries["grasp"]
    assert grasp["language"]["description"] == "Grasp Object"
    assert {"apple", "orange", "box", "cup", "kettle"} & set(grasp["vision"]["objects"])
    assert grasp["demonstration"]["reward"]["type"] == "sparse"
    assert grasp["demonstration"]["duration_s"]["left"]["median"] > 0
    assert grasp["demonstration"]["episode_refs"]["right"], "references into pa_dataset"
    assert index.entries["tilt"]["demonstration"]["episode_refs"]["left"], "left-handed tilts are demonstrated"


@pytest.mark.parametrize("text, pa", [("seize the peach with your right hand", "grasp"),
                                      ("shut the drawer", "push"), ("open up the cabinet drawer", "pull"),
                                      ("tip the kettle so water flows into the cup", "tilt"),
                                      ("drop the box into the drawer and let it rest", "release")])
def test_retrieval_of_paraphrases(rag, text, pa):
    embedder, index = rag
    hits = index.search(embedder, text, k=3)
    assert hits[0].pa == pa and len({h.pa for h in hits}) == 3
    assert hits[0].score >= hits[1].score >= hits[2].score


def test_retrieval_top1_on_the_request_set(rag):
    embedder, index = rag
    reqs = json.loads(REQUESTS.read_text())["requests"]
    assert len(reqs) >= 40
    hits = [index.search(embedder, r["text"], k=1)[0].pa for r in reqs]
    assert np.mean([h == r["pa"] for h, r in zip(hits, reqs)]) >= 0.9


def test_eq1_is_argmax_cosine(rag):
    embedder, index = rag
    q = embedder.encode([mask_entities("pour from the kettle into the cup")])[0]
    sims = index.vectors @ q
    assert index.retrieve(q, k=1)[0].pa == index.pas[int(np.argmax(sims))]
    np.testing.assert_allclose(np.linalg.norm(index.vectors, axis=1), 1.0, atol=1e-5)
    with pytest.raises(ValueError, match="k must be"):
        index.retrieve(q, k=0)


def test_lh_requests_split_and_retrieve(rag):
    embedder, index = rag
    clauses = split_request(TASKS["lh2"].request)
    assert clauses == ["Pick up two objects", "relocate them into the drawer", "push the drawer door"]
    assert [index.search(embedder, c, 1)[0].pa for c in clauses] == ["grasp", "release", "push"]


def test_storage_round_trip(rag, tmp_path):
    embedder, index = rag
    index.save(tmp_path / "d_rag")
    back = RagIndex.load(tmp_path / "d_rag")
    assert back.pas == index.pas and back.entries == index.entries
    np.testing.assert_array_equal(back.vectors, index.vectors)
    q = embedder.encode(["close the drawer"])[0]
    assert [h.pa for h in back.retrieve(q, 3)] == [h.pa for h in index.retrieve(q, 3)]
    with pytest.raises(FileNotFoundError, match="keys.parquet"):
        RagIndex.load(tmp_path / "nothing")
