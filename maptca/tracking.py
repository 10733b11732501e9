"""MLflow tracking: one run per training or evaluation asset, on a local sqlite store by default.

A run is tagged with the Dagster run id, asset key, partition, method and code version, so runs of different
methods compare side by side in the MLflow UI, and with the machine it ran on (`maptca.host.host_tags`: a seed
fixes a training on one kind of CPU only). A training that resumes after an interruption continues its
MLflow run (its id is kept with the training state), so its metric curves have no gaps or duplicates.

MLflow 3 refuses a plain file store, so the default is ``sqlite:///<root>/mlflow.db`` with artifacts under
``<root>/artifacts`` (set explicitly: otherwise they land in ``./mlruns`` of whatever folder the process runs
in). Any tracking URI (e.g. ``http://mlflow:5000``) may be given instead; it is checked for reachability before
any work starts, so a run never trains for an hour and then loses its metrics.
"""

from __future__ import annotations

import logging
import math
import os
import urllib.error
import urllib.request
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from maptca.host import host_tags

log = logging.getLogger(__name__)


class TrackingError(RuntimeError):
    """The MLflow tracking server cannot be used."""


def local_store_uri(root: str | Path) -> str:
    return f"sqlite:///{Path(root).resolve() / 'mlflow.db'}"


def check_reachable(uri: str, timeout_s: float = 5.0) -> None:
    """Raises TrackingError unless an http(s) tracking server answers (a local sqlite store always does)."""
    if not uri.startswith(("http://", "https://")):
        return
    url = uri.rstrip("/") + "/health"
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as r:
            if r.status >= 400:
                raise TrackingError(f"MLflow tracking server {uri} answered HTTP {r.status} at {url}")
    except (urllib.error.URLError, OSError, TimeoutError) as e:
        reason = getattr(e, "reason", e)
        raise TrackingError(f"MLflow tracking server {uri} is unreachable ({reason}); start it, or leave "
                            "tracking_uri empty to use the local sqlite store") from None


@dataclass
class Tracker:
    """Where runs go.

    Attributes:
        uri: tracking URI; empty: the local sqlite store under `root`.
        root: folder of the local store and of its artifacts.
        experiment: experiment name (one per LH task partition by convention: ``maptca/<partition>``).
    """

    root: str | Path
    experiment: str
    uri: str = ""
    _artifacts: Path = field(init=False)

    def __post_init__(self):
        self.root = Path(self.root).resolve()
        self._artifacts = self.root / "artifacts"
        self.uri = self.uri or local_store_uri(self.root)

    def _client(self):
        import mlflow

        if not self.uri.startswith(("http://", "https://")):
            self.root.mkdir(parents=True, exist_ok=True)
        check_reachable(self.uri)
        mlflow.set_tracking_uri(self.uri)
        exp = mlflow.get_experiment_by_name(self.experiment)
        if exp is None:
            location = None if self.uri.startswith(("http://", "https://")) else self._artifacts.as_uri()
            exp_id = mlflow.create_experiment(self.experiment, artifact_location=location)
        else:
            exp_id = exp.experiment_id
        return mlflow, exp_id

    @contextmanager
    def run(self, name: str, tags: dict[str, str], params: dict, resume_run_id: str | None = None
            ) -> Iterator["RunLogger"]:
        """An MLflow run (resumed by id when given and still present); ended FAILED if the block raises."""
        mlflow, exp_id = self._client()
        run = None
        if resume_run_id:
            try:
                run = mlflow.start_run(run_id=resume_run_id)
            except Exception:  # noqa: BLE001 - a deleted run: start a new one
                run = None
        if run is None:
            run = mlflow.start_run(experiment_id=exp_id, run_name=name, tags={**host_tags(), **tags})
            mlflow.log_params({k: _param(v) for k, v in params.items()})
        logger = RunLogger(mlflow, run.info.run_id)
        try:
            yield logger
        except BaseException:
            mlflow.end_run(status="FAILED")
            raise
        mlflow.end_run(status="FINISHED")


def _param(v) -> str:
    s = str(v)
    return s if len(s) <= 500 else s[:497] + "..."


class RunLogger:
    """Metrics and artifacts of one active run (a `MetricsSink`: call it with (metrics, step))."""

    def __init__(self, mlflow, run_id: str):
        self.mlflow, self.run_id = mlflow, run_id

    def __call__(self, metrics: dict[str, float], step: int) -> None:
        clean = {k: float(v) for k, v in metrics.items() if v is not None and math.isfinite(float(v))}
        self.mlflow.log_metrics(clean, step=int(step))

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        self.mlflow.log_artifact(os.fspath(path), artifact_path=artifact_path)
