"""When plan steps finish, given their durations, each arm's order and the waits between arms."""

from __future__ import annotations

from collections.abc import Sequence


def finish_times(steps: Sequence) -> dict[str, float]:
    """Step id -> finish time (s): a step starts when its arm's previous step and every step in its `after`
    have finished. Raises ValueError on an unknown `after` id or a cycle."""
    ids = {s.id for s in steps}
    prev: dict[str, str | None] = {}
    last: dict[str, str] = {}
    for s in steps:
        prev[s.id] = last.get(s.arm)
        last[s.arm] = s.id
    by_id = {s.id: s for s in steps}
    done: dict[str, float] = {}
    visiting: set[str] = set()

    def finish(sid: str) -> float:
        if sid in done:
            return done[sid]
        if sid in visiting:
            raise ValueError(f"the plan's waits form a cycle through step {sid!r}")
        visiting.add(sid)
        s = by_id[sid]
        deps = [d for d in s.after] + ([prev[sid]] if prev[sid] else [])
        unknown = [d for d in deps if d not in ids]
        if unknown:
            raise ValueError(f"step {sid!r} waits for unknown step(s) {unknown}; known: {sorted(ids)}")
        start = max((finish(d) for d in deps), default=0.0)
        visiting.discard(sid)
        done[sid] = start + s.duration_s
        return done[sid]

    for s in steps:
        finish(s.id)
    return done
