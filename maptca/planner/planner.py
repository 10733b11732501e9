"""MAP: request + scene + retrieved context -> validated plan and reward spec, with a bounded repair loop.

A reply that fails the schema or any validation check is sent back with the list of errors, up to
`max_attempts` replies in all; then `PlanningError` says what was wrong with the last one. Nothing invalid is
ever returned.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from maptca.planner.backends import Backend, BackendConfig
from maptca.planner.request import PlanRequest, build_request
from maptca.planner.schema import PlannerReply
from maptca.planner.validate import Reachability, parse_reply, validate_reply
from maptca.rag.database import RagIndex
from maptca.rag.embedder import Embedder
from maptca.sim.nominal import planning_scene


class PlanningError(RuntimeError):
    """No valid plan within the allowed attempts."""

    def __init__(self, message: str, attempts: list[dict]):
        super().__init__(message)
        self.attempts = attempts


@dataclass
class PlanResult:
    reply: PlannerReply
    request: PlanRequest
    backend: str
    attempts: list[dict] = field(default_factory=list)   # per reply: raw text, errors, cached


def plan(req: PlanRequest, backend: Backend, reach: Reachability | None, max_attempts: int = 3) -> PlanResult:
    """Asks `backend` until a reply passes validation (see the module docstring)."""
    if max_attempts < 1:
        raise ValueError(f"max_attempts must be >= 1; got {max_attempts}")
    attempts: list[dict] = []
    errors: list[str] | None = None
    for _ in range(max_attempts):
        raw, info = backend.reply(req, errors)
        reply, errs = parse_reply(raw)
        if reply is not None:
            errs = validate_reply(reply, req.env_d, reach, req.t_max)
        attempts.append({"raw": raw, "errors": errs, "cached": info.get("cached", False),
                         "messages": info.get("messages")})
        if not errs:
            return PlanResult(reply, req, backend.label, attempts)
        errors = errs
    raise PlanningError(f"planner backend {backend.label}: no valid plan for {req.request!r} after "
                        f"{len(attempts)} replies; the last one: " + "; ".join(errors[:6]), attempts)


def plan_request(request: str, task: str, objects: tuple[str, ...], index: RagIndex, embedder: Embedder,
                 backend: BackendConfig, max_attempts: int = 3, use_context: bool = True, k: int = 3) -> PlanResult:
    """Plans `request` on the nominal scene of `task` with `objects` (the console command and the assets)."""
    env = planning_scene(task, objects)
    try:
        req = build_request(request, env.scene_descriptor(), index, embedder, k=k, use_context=use_context)
        return plan(req, Backend(backend), Reachability(env.model), max_attempts)
    finally:
        env.close()
