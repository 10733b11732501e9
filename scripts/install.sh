#!/usr/bin/env bash
# Creates the virtual environment and installs the pinned stack (recipe: shared/docs/stack.md; every
# transitive version fixed by constraints.txt).
# torch goes in first and alone so that nothing later pulls a CUDA build; lerobot 0.4.4 caps torch < 2.11
# in its metadata but its dataset code runs on 2.13, hence --no-deps.
set -euo pipefail
VENV=${1:-.venv}
[ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
PIP="$VENV/bin/pip"
"$PIP" install -q -U pip
"$PIP" install -q torch==2.13.0 -c constraints.txt
"$PIP" install -q -r requirements.txt -c constraints.txt   # the exact tested set
"$PIP" install -q --no-deps lerobot==0.4.4
# Dagster's Kubernetes and Celery executors (MAPTCA_EXECUTOR, pipelines/executors.py): their newest release pins
# dagster 1.13.27 exactly; against 1.13.28 they load and validate (tests/test_executors.py), hence --no-deps
"$PIP" install -q --no-deps dagster-k8s==0.29.27 dagster-celery==0.29.27
"$PIP" install -q --no-deps -e .
echo "installed into $VENV"
