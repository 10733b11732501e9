"""Run presets: one place that says how big a run is.

- ``smoke``: tests and CI; seconds to a few minutes.
- ``default``: the README's ``make run`` on a 2-core laptop; every asset real, reduced sizes.
- ``paper``: the paper's scale (500 parallel envs, 25+ trials); for a GPU box or a cluster.

Each preset is a plain Dagster run-config dict (``{"ops": {asset_name: {"config": {...}}}}``). Assets add
their sections here as they gain ``Config`` classes; an asset without a section runs with its defaults.
"""

from __future__ import annotations

import copy
from typing import Any

PRESETS: dict[str, dict[str, Any]] = {
    # one recording round: every (PA, arm) demonstrated about once; a few seconds of simulation
    "smoke": {"ops": {"pa_dataset": {"config": {"rounds": 1, "rrd_episodes_per_pa": 1}},
                      "lh_demo": {"config": {"demos": 1, "max_tries": 8}}}},
    # enough demos per PA and arm for retrieval and LH-demo synthesis, about a minute here
    "default": {"ops": {"pa_dataset": {"config": {"rounds": 6}}, "lh_demo": {"config": {"demos": 4, "max_tries": 16}}}},
    "paper": {"ops": {"pa_dataset": {"config": {"rounds": 50, "workers": 8}},
                      "lh_demo": {"config": {"demos": 50, "max_tries": 200}}}},
}


def run_config(preset: str) -> dict[str, Any]:
    """A fresh copy of the run config of `preset` (callers may edit it freely)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid presets: {sorted(PRESETS)}")
    return copy.deepcopy(PRESETS[preset])
