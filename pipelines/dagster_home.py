"""The Dagster instance's home: where it is and the dagster.yaml it starts with. Kept free of the asset graph's
imports, so `make dev` can prepare the home before `dagster dev` loads anything."""

from __future__ import annotations

import os
from pathlib import Path

from maptca.io_utils import atomic_write_text

# Telemetry off: these machines are offline. The `maptca` library logs through Python's logging (it imports no
# dagster); managing its loggers puts those lines (resumes, validation choices, evaluation-cache hits) into each
# run's structured event log, where the UI shows and filters them, instead of only into stderr.
DAGSTER_YAML = ("telemetry:\n  enabled: false\n"
                "python_logs:\n  managed_python_loggers:\n    - maptca\n  python_log_level: INFO\n")
_EARLIER_DAGSTER_YAML = "telemetry:\n  enabled: false\n"   # what earlier versions wrote: upgraded in place


def ensure_dagster_home() -> Path:
    """Resolves $DAGSTER_HOME (default ./.dagster_home), creating it and its dagster.yaml (`DAGSTER_YAML`) if
    missing. A dagster.yaml a user wrote is left as it is."""
    home = Path(os.environ.get("DAGSTER_HOME") or ".dagster_home").resolve()
    home.mkdir(parents=True, exist_ok=True)
    cfg = home / "dagster.yaml"
    if not cfg.exists() or cfg.read_text() == _EARLIER_DAGSTER_YAML:
        atomic_write_text(cfg, DAGSTER_YAML)
    os.environ["DAGSTER_HOME"] = str(home)
    return home
