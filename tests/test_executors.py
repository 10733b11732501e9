"""The executor is a deployment setting: each one the project documents loads and validates its config, and the
whole code location validates with it (Dagster's own CLI), without reaching a cluster."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from pipelines.executors import EXECUTORS, executor_config, executor_from_env

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", EXECUTORS)
def test_every_executor_loads_with_its_deploy_config(name):
    ex = executor_from_env({"MAPTCA_EXECUTOR": name, "MAPTCA_MAX_CONCURRENT": "2"})
    assert ex.name == name


def test_a_bad_executor_setting_is_rejected_naming_it(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="MAPTCA_EXECUTOR .* got 'slurm'"):
        executor_from_env({"MAPTCA_EXECUTOR": "slurm"})
    from dagster_k8s import k8s_job_executor

    import pipelines.executors as executors

    (tmp_path / "k8s.yaml").write_text("max_concurrent: many\n")
    monkeypatch.setattr(executors, "DEPLOY", tmp_path)
    with pytest.raises(ValueError, match=r"k8s.yaml: not a valid k8s executor config: .*max_concurrent"):
        executor_config("k8s", k8s_job_executor)


@pytest.mark.parametrize("name", ["k8s", "celery"])
def test_the_code_location_validates_with_a_cluster_executor(name, tmp_path):
    env = {**os.environ, "MAPTCA_EXECUTOR": name, "DAGSTER_HOME": str(tmp_path), "PYTHONPATH": str(REPO)}
    (tmp_path / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    out = subprocess.run([sys.executable, "-m", "dagster", "definitions", "validate", "-m", "pipelines.definitions"],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    probe = ("from pipelines.definitions import defs; "
             "print({j.name: j.executor_def.name for j in defs.get_repository_def().get_all_jobs()})")
    jobs = subprocess.run([sys.executable, "-W", "ignore", "-c", probe], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=300)
    assert jobs.returncode == 0, jobs.stderr[-2000:]
    assert f"'main_job': '{name}'" in jobs.stdout and f"'reevaluation_job': '{name}'" in jobs.stdout


def test_the_paper_preset_validates_for_a_gpu_machine():
    from assets_defs.presets import run_config
    from pipelines import run_main

    config = run_main.apply_overrides(run_config("paper"), ["dappo_checkpoint.num_envs=500"])
    run_main.validate_config(config)
    assert config["ops"]["dappo_checkpoint"]["config"]["num_envs"] == 500
