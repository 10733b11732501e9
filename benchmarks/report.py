"""The one way a benchmark ends: its result with ``targets`` and ``targets_met``, printed as the last line
(one JSON object) and returned."""

from __future__ import annotations

import json


def finish(out: dict, targets: dict[str, float], at_most: tuple[str, ...] = ()) -> dict:
    """Adds ``targets`` and ``targets_met`` (``out[k] >= target``, or ``<=`` for the keys in `at_most`) to
    `out`, prints it as one JSON line and returns it."""
    out["targets"] = targets
    out["targets_met"] = {k: bool(out[k] <= t if k in at_most else out[k] >= t) for k, t in targets.items()}
    print(json.dumps(out), flush=True)
    return out
