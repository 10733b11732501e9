#!/usr/bin/env bash
# Rewrites constraints.txt from a venv installed without it (after a deliberate upgrade): its pip freeze, less
# the packages scripts/install.sh pins itself (torch, torchvision, lerobot, dagster-k8s, dagster-celery) and
# maptca. The header comment is kept.
set -euo pipefail
VENV=${1:-.venv}
{ grep '^#' constraints.txt
  "$VENV/bin/pip" freeze | grep -v -E '^(-e|#)|^(torch|torchvision|lerobot|dagster-k8s|dagster-celery|maptca)==' | sort -f
} > constraints.txt.new
mv constraints.txt.new constraints.txt
