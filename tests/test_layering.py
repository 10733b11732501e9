"""Imports go one way (pipelines -> assets_defs -> maptca): the library never imports Dagster."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DAGSTER_IMPORT = re.compile(r"^\s*(import dagster|from dagster)", re.MULTILINE)


def test_library_source_never_imports_dagster():
    offenders = [str(p.relative_to(ROOT)) for p in sorted((ROOT / "maptca").rglob("*.py"))
                 if DAGSTER_IMPORT.search(p.read_text(encoding="utf-8"))]
    assert not offenders, f"maptca/ must not import dagster: {offenders}"


def test_importing_the_env_loads_no_dagster():
    code = "import sys, maptca.sim.env; print('dagster' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
