"""The ``d_rag`` asset: the embedded Bi-RAG database built from the DPA."""

# No `from __future__ import annotations` here: Dagster checks the `context` annotation at definition time.
import hashlib
import json

from dagster import AssetExecutionContext, Config, DataVersion, MaterializeResult, MetadataValue, asset
from pydantic import Field

from assets_defs.code_version import code_version_of
from assets_defs.lineage import latest_path
from assets_defs.pa_dataset import pa_dataset
from assets_defs.resources import Storage
from maptca.rag.database import ENTRIES_FILE, KEYS_FILE, RagIndex, build_entries
from maptca.rag.embedder import Embedder

D_RAG_CODE_VERSION = code_version_of("maptca.rag.database", "maptca.rag.embedder",
                                     extra_files=["maptca/planner/prompts/primitive_actions.json"])
MANIFEST = "manifest.json"


class DRagConfig(Config):
    """The embedding model: the packaged all-MiniLM-L6-v2 unless a local sentence-transformers folder is given."""

    model_path: str | None = Field(default=None, description="local sentence-transformers model folder")
    device: str = Field(default="cpu", description="torch device for the embedder, e.g. 'cuda'")


@asset(code_version=D_RAG_CODE_VERSION, group_name="planner", kinds={"pyarrow"}, deps=[pa_dataset])
def d_rag(context: AssetExecutionContext, config: DRagConfig, storage: Storage) -> MaterializeResult:
    """Bi-RAG database D_RAG: per PA its language, vision and demonstration affordances, with embedded keys."""
    dpa_root = latest_path(context, pa_dataset.key)
    embedder = Embedder(config.model_path, config.device)
    entries = build_entries(dpa_root)
    index = RagIndex.build(entries, embedder)
    dpa_version = context.instance.get_latest_materialization_event(pa_dataset.key).asset_materialization.tags.get(
        "dagster/data_version", "?")
    with storage.atomic_dir("d_rag") as tmp:
        index.save(tmp)
        (tmp / MANIFEST).write_text(json.dumps({"model": embedder.name, "dim": embedder.dim, "dpa": dpa_root,
                                                "dpa_data_version": dpa_version, "keys": len(index.texts)}, indent=1))
        digest = hashlib.sha256((tmp / KEYS_FILE).read_bytes() + (tmp / ENTRIES_FILE).read_bytes()).hexdigest()[:16]
    rows = ["| PA | keys | DPA episodes | objects | median duration left / right [s] |", "|---|---|---|---|---|"]
    for p, e in entries.items():
        d = e["demonstration"]["duration_s"]
        dur = " / ".join(f"{d[a]['median']:.1f}" if d[a] else "-" for a in ("left", "right"))
        rows.append(f"| {p} | {index.pas.count(p)} | {e['demonstration']['episodes']} | "
                    f"{', '.join(e['vision']['objects'])} | {dur} |")
    return MaterializeResult(data_version=DataVersion(digest), metadata={
        "path": MetadataValue.path(str(storage.path("d_rag"))), "model": embedder.name, "keys": len(index.texts),
        "dpa_data_version": dpa_version, "entries": MetadataValue.md("\n".join(rows))})
