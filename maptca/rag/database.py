"""D_RAG, the Bi-RAG database: per primitive action, its language, vision and demonstration affordances joined
into one entry, and the embedded retrieval keys v(i, q) that point at it.

Retrieval keys per PA: its Table I description, its role-descriptor text, its phrasings, and the language
tasks of its DPA episodes ("grasp the apple with the left hand", ...). Retrieval is the paper's eq. (1): the
key with the largest cosine similarity to the query decides the PA; top-k returns the best key per PA.
Stored with pyarrow: ``keys.parquet`` (index, PA, kind, text, vector) and ``entries.parquet`` (PA, entry JSON).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from statistics import median

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from maptca.data.dpa import read_dpa_meta
from maptca.rag.embedder import Embedder
from maptca.sim.objects import CATALOGUE
from maptca.sim.robot import ARMS
from maptca.sim.tasks import PA_DESCRIPTIONS, PRIMITIVE_ACTIONS

PROMPTS = Path(__file__).resolve().parents[1] / "planner" / "prompts"
KEYS_FILE, ENTRIES_FILE = "keys.parquet", "entries.parquet"
EPISODE_REFS_PER_ARM = 50

# what each PA reads of the scene description Env_d (see BimanualEnv.scene_descriptor)
ENV_D_FIELDS = {
    "grasp": ["objects[].position", "objects[].quaternion", "objects[].shape", "objects[].half_extents"],
    "lift": ["objects[].position"],
    "move": ["objects[].position", "targets[].centre", "targets[].radius", "targets[].half_extents", "targets[].top"],
    "release": ["objects[].position", "targets[].centre", "targets[].floor", "targets[].top"],
    "pull": ["objects[drawer].position", "fixtures"],
    "push": ["objects[].position", "targets[].centre", "targets[].radius", "fixtures"],
    "hold": ["objects[].position"],
    "tilt": ["objects[kettle].position", "objects[cup].position", "targets[cup].centre"],
}


def pa_language() -> dict[str, dict]:
    """The language affordance of each PA (``planner/prompts/primitive_actions.json``)."""
    data = json.loads((PROMPTS / "primitive_actions.json").read_text())
    missing = [p for p in PRIMITIVE_ACTIONS if p not in data]
    if missing:
        raise ValueError(f"primitive_actions.json lacks PA(s) {missing}")
    return data


def build_entries(dpa_root: str | Path) -> dict[str, dict]:
    """One entry per PA from the DPA at `dpa_root`: language, vision and demonstration affordances."""
    meta, rows = read_dpa_meta(dpa_root)
    lang = pa_language()
    entries = {}
    for p in PRIMITIVE_ACTIONS:
        mine = [r for r in rows if r["pa"] == p]
        objects = sorted({r["object"] for r in mine})
        sizes = {o: list(CATALOGUE[o].half_extents) for o in objects if o in CATALOGUE}
        durations = {arm: _duration_summary([r["duration_s"] for r in mine if r["arm"] == arm]) for arm in ARMS}
        entries[p] = {
            "pa": p,
            "language": {"description": PA_DESCRIPTIONS[p], "text": lang[p]["text"], "phrases": lang[p]["phrases"],
                         "examples": sorted({r["language"] for r in mine})[:12]},
            "vision": {"objects": objects, "object_kinds": sorted({CATALOGUE[o].kind for o in objects if o in CATALOGUE}),
                       "object_half_extents": sizes, "targets": sorted({r["target"] for r in mine if r["target"]}),
                       "env_d_fields": ENV_D_FIELDS[p]},
            "demonstration": {
                "reward": meta["pa_specs"][p]["reward"], "success_conditions": meta["pa_specs"][p]["success_conditions"],
                "duration_s": durations, "episodes": len(mine),
                "episode_refs": {arm: [int(r["episode_index"]) for r in mine if r["arm"] == arm][:EPISODE_REFS_PER_ARM]
                                 for arm in ARMS},
                "dataset": meta["repo_id"]},
        }
    return entries


def _duration_summary(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    return {"median": round(median(values), 3), "min": round(min(values), 3), "max": round(max(values), 3)}


def entry_text(entry: dict) -> str:
    """The entry as the planner reads it in its context (one compact paragraph)."""
    d, v = entry["demonstration"], entry["vision"]
    dur = ", ".join(f"{arm} {s['median']:.1f} s" for arm, s in d["duration_s"].items() if s)
    conds = "; ".join(c["text"] for c in d["success_conditions"])
    return (f"[{entry['pa']}] {entry['language']['text']} Demonstrated on: {', '.join(v['objects']) or '-'}"
            f"{' toward ' + ', '.join(v['targets']) if v['targets'] else ''}. Typical duration: {dur or '-'}. "
            f"Success when: {conds}. Sparse reward: {d['reward']['text']}.")


# Retrieval decides *which action*; which object and target come from Env_d. So names of things are masked in
# keys and queries alike ("grasp the apple" and "seize the peach" both read "... the object"), and the verbs
# decide the similarity rather than the fruit.
_OBJECT_WORDS = sorted(set(CATALOGUE) | {"kettle", "cup", "mug", "pot", "can", "bar", "bottle", "item", "brick",
                                         "fruit", "toy", "spam can", "soap bar", "brick toy", "cleanser bottle"},
                       key=len, reverse=True)
_PLACE_WORDS = {"container": ("bowl", "drawer", "tray", "cabinet", "cabinet drawer"),
                "zone": ("serving zone", "serve zone", "serving area", "person", "serve_zone", "person_zone"),
                "spot": ("pour spot", "pouring spot", "pour_spot")}
_PLACE = {w: generic for generic, words in _PLACE_WORDS.items() for w in words}
_MASK = re.compile(r"\b(" + "|".join(re.escape(w) for w in sorted(set(_OBJECT_WORDS) | set(_PLACE), key=len, reverse=True))
                   + r")s?\b", re.IGNORECASE)


def mask_entities(text: str) -> str:
    """`text` with the names of movable objects replaced by "object" and of places by what kind of place they
    are ("container", "zone", "spot"): the verbs, not the fruit or the furniture, should decide the PA."""
    return _MASK.sub(lambda m: _PLACE.get(m.group(1).lower(), "object"), text)


def retrieval_keys(entries: dict[str, dict]) -> list[tuple[str, str, str]]:
    """(PA, kind, text) of every retrieval key (duplicates after masking dropped)."""
    keys = []
    for p, e in entries.items():
        lang = e["language"]
        keys.append((p, "description", lang["description"]))
        keys.append((p, "text", lang["text"]))
        keys += [(p, "phrase", t) for t in lang["phrases"]]
        keys += [(p, "demo", t) for t in lang["examples"]]
    seen, out = set(), []
    for p, kind, t in keys:
        if (p, mask_entities(t)) not in seen:
            seen.add((p, mask_entities(t)))
            out.append((p, kind, t))
    return out


@dataclass(frozen=True)
class Hit:
    """One retrieved PA: its best-matching key and that key's cosine similarity to the query."""

    pa: str
    score: float
    key: str


class RagIndex:
    """The embedded D_RAG: keys (vectors) and the PA entries they point at."""

    def __init__(self, pas: list[str], kinds: list[str], texts: list[str], vectors: np.ndarray,
                 entries: dict[str, dict], model: str):
        self.pas, self.kinds, self.texts = list(pas), list(kinds), list(texts)
        self.vectors = np.asarray(vectors, dtype=np.float32)   # (n_keys, dim), unit norm
        self.entries, self.model = entries, model

    @classmethod
    def build(cls, entries: dict[str, dict], embedder: Embedder) -> "RagIndex":
        keys = retrieval_keys(entries)
        vectors = embedder.encode([mask_entities(t) for _, _, t in keys])
        return cls([k[0] for k in keys], [k[1] for k in keys], [k[2] for k in keys], vectors, entries, embedder.name)

    def search(self, embedder: Embedder, query: str, k: int = 3) -> list[Hit]:
        """The top-`k` PAs for a text query (masked like the keys)."""
        return self.retrieve(embedder.encode([mask_entities(query)])[0], k)

    def retrieve(self, query_vector: np.ndarray, k: int = 3) -> list[Hit]:
        """The top-`k` PAs for a unit-norm query vector; the first is eq. (1)'s argmax."""
        if k < 1:
            raise ValueError(f"k must be >= 1; got {k}")
        sims = self.vectors @ np.asarray(query_vector, dtype=np.float32).reshape(-1)
        best: dict[str, Hit] = {}
        for i in np.argsort(-sims):
            p = self.pas[i]
            if p not in best:
                best[p] = Hit(p, float(sims[i]), self.texts[i])
                if len(best) == k:
                    break
        return list(best.values())

    def save(self, folder: str | Path) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        keys = pa.table({"index": list(range(len(self.pas))), "pa": self.pas, "kind": self.kinds, "text": self.texts,
                         "vector": pa.array(list(self.vectors), type=pa.list_(pa.float32()))})
        pq.write_table(keys.replace_schema_metadata({"model": self.model}), folder / KEYS_FILE)
        pq.write_table(pa.table({"pa": list(self.entries), "entry": [json.dumps(e) for e in self.entries.values()],
                                 "text": [entry_text(e) for e in self.entries.values()]}), folder / ENTRIES_FILE)

    @classmethod
    def load(cls, folder: str | Path) -> "RagIndex":
        folder = Path(folder)
        for f in (KEYS_FILE, ENTRIES_FILE):
            if not (folder / f).exists():
                raise FileNotFoundError(f"{folder / f} is missing: {folder} is no D_RAG folder")
        keys = pq.read_table(folder / KEYS_FILE)
        vectors = np.stack(keys.column("vector").to_numpy(zero_copy_only=False)).astype(np.float32)
        if not np.all(np.isfinite(vectors)):
            raise ValueError(f"{folder / KEYS_FILE} holds non-finite vectors")
        entries = {r["pa"]: json.loads(r["entry"]) for r in pq.read_table(folder / ENTRIES_FILE).to_pylist()}
        model = (keys.schema.metadata or {}).get(b"model", b"?").decode()
        return cls(keys.column("pa").to_pylist(), keys.column("kind").to_pylist(), keys.column("text").to_pylist(),
                   vectors, entries, model)


def split_request(request: str) -> list[str]:
    """The clauses of an LH request, each retrieved on its own ("Pick up X, relocate it, and then push Y")."""
    parts = re.split(r",\s*(?:and\s+)?(?:then\s+)?|\s+and\s+then\s+|\s+then\s+|;\s*", request.strip().rstrip("."))
    return [p.strip() for p in parts if p and p.strip()]
