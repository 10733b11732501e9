"""The planner's input: the request T_d, the scene (Env_d), the retrieved context, P_desc's t_max."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from maptca.rag.database import Hit, RagIndex, entry_text, split_request
from maptca.rag.embedder import Embedder
from maptca.sim.tasks import PRIMITIVE_ACTIONS

PROMPTS = Path(__file__).resolve().parent / "prompts"
T_MAX_S = 60.0   # P_desc's maximum LH task duration


@dataclass
class PlanRequest:
    """Everything a backend may use. `retrieved` holds, per clause of the request, the top-k PA hits."""

    request: str
    env_d: dict
    retrieved: list[tuple[str, list[Hit]]]
    context: list[str]                                 # entry texts of the retrieved PAs (T_d-hat's context)
    durations: dict[str, dict[str, float]] = field(default_factory=dict)   # PA -> arm -> typical seconds
    t_max: float = T_MAX_S

    def messages(self, schema: dict, errors: list[str] | None = None) -> list[dict[str, str]]:
        """Chat messages for a language-model backend: P_desc as the system prompt; T_d, the retrieved context
        and Env_d as the user prompt; the errors of the previous attempt, if any."""
        lang = json.loads((PROMPTS / "primitive_actions.json").read_text())
        system = (PROMPTS / "role_descriptor.md").read_text().format(
            pa_list=", ".join(PRIMITIVE_ACTIONS), t_max=self.t_max,
            pa_descriptions="\n".join(f"  - {p}: {lang[p]['text']}" for p in PRIMITIVE_ACTIONS))
        user = (PROMPTS / "request.md").read_text().format(
            request=self.request, context="\n".join(self.context) or "(none)",
            env_d=json.dumps(self.env_d, indent=1), schema=json.dumps(schema))
        msgs = [{"role": "system", "content": system}, {"role": "user", "content": user}]
        if errors:
            msgs.append({"role": "user", "content": (PROMPTS / "repair.md").read_text().format(
                errors="\n".join(f"- {e}" for e in errors))})
        return msgs


def build_request(request: str, env_d: dict, index: RagIndex, embedder: Embedder, k: int = 3,
                  use_context: bool = True, t_max: float = T_MAX_S) -> PlanRequest:
    """Retrieves per clause of `request` (eq. (1) plus top-k) and assembles T_d-hat."""
    if not request or not request.strip():
        raise ValueError("request must be a non-empty sentence")
    retrieved = [(clause, index.search(embedder, clause, k)) for clause in split_request(request)]
    pas = list(dict.fromkeys(h.pa for _, hits in retrieved for h in hits))
    context = [entry_text(index.entries[p]) for p in pas] if use_context else []
    durations = {p: {arm: s["median"] for arm, s in e["demonstration"]["duration_s"].items() if s}
                 for p, e in index.entries.items()}
    return PlanRequest(request, env_d, retrieved, context, durations, t_max)
