"""The executor is a deployment setting: ``MAPTCA_EXECUTOR`` picks Dagster's own executor for every job, with
its config from ``deploy/<name>.yaml`` (edit that file, not the code, to point at a cluster).

- ``multiprocess`` (default): steps of a run in separate processes, at most ``MAPTCA_MAX_CONCURRENT`` (default:
  the machine's cores) at once, so independent steps (``tca_checkpoint`` and ``damat_checkpoint`` of one task)
  run side by side;
- ``in_process``: every step in the run's process (debugging);
- ``k8s``: ``dagster_k8s.k8s_job_executor``, one Kubernetes job per step (``deploy/k8s.yaml``: image, namespace,
  resources; GPU nodes for the training steps via ``step_k8s_config``);
- ``celery``: ``dagster_celery.celery_executor``, steps on Celery workers (``deploy/celery.yaml``: broker).
"""

from __future__ import annotations

import os
from pathlib import Path

import yaml
from dagster import in_process_executor, multiprocess_executor

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
EXECUTORS = ("multiprocess", "in_process", "k8s", "celery")


def executor_config(name: str, executor_def=None) -> dict:
    """The executor config of `name` from ``deploy/<name>.yaml`` (empty when there is no such file), checked
    against `executor_def`'s config schema when given (a bad file fails here, naming it and the field)."""
    f = DEPLOY / f"{name}.yaml"
    config = (yaml.safe_load(f.read_text()) or {}) if f.exists() else {}
    if executor_def is not None:
        from dagster._config import process_config

        result = process_config(executor_def.config_schema.config_type, config)
        if not result.success:
            raise ValueError(f"{f}: not a valid {executor_def.name} executor config: "
                             + "; ".join(e.message for e in result.errors))
    return config


def executor_from_env(environ: dict | None = None):
    """The ExecutorDefinition ``MAPTCA_EXECUTOR`` names, configured from its deploy file."""
    env = os.environ if environ is None else environ
    name = env.get("MAPTCA_EXECUTOR", "multiprocess")
    if name not in EXECUTORS:
        raise ValueError(f"MAPTCA_EXECUTOR must be one of {list(EXECUTORS)}; got {name!r}")
    if name == "multiprocess":
        return multiprocess_executor.configured({"max_concurrent": int(env.get("MAPTCA_MAX_CONCURRENT") or os.cpu_count() or 1)})
    if name == "in_process":
        return in_process_executor
    if name == "k8s":
        from dagster_k8s import k8s_job_executor

        return k8s_job_executor.configured(executor_config("k8s", k8s_job_executor))
    from dagster_celery import celery_executor

    return celery_executor.configured(executor_config("celery", celery_executor))
