"""The whole graph's incremental rerun: a `smoke` materialization of one variant from nothing, then the same
command again with nothing changed (which must recompute nothing).

Both go through `pipelines.run_main.run` against one fresh Dagster instance and output folder (a temp dir),
as `make run` does; ``noop_vs_smoke`` = ``noop_rerun_s / smoke_run_s`` (target <= 0.1). The second run must
report no materialization, else the benchmark fails. The last line printed is one JSON object.

    python -m benchmarks.pipeline [--partitions lh1]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from benchmarks.report import finish

TARGETS = {"noop_vs_smoke": 0.1}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--partitions", nargs="+", default=["lh1"])
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="maptca-bench-pipeline-"))
    os.environ["DAGSTER_HOME"] = str(tmp / "dagster_home")
    from pipelines import run_main

    kw = {"output_root": str(tmp / "outputs"), "datasets_root": str(tmp / "datasets")}
    t0 = time.perf_counter()
    first = run_main.run("smoke", args.partitions, **kw)
    smoke_s = time.perf_counter() - t0
    print(f"[pipeline] smoke run: {smoke_s:.1f} s, materialized {sum(len(v) for v in first.values())} asset partitions",
          flush=True)
    t0 = time.perf_counter()
    second = run_main.run("smoke", args.partitions, **kw)
    noop_s = time.perf_counter() - t0
    recomputed = {k: v for k, v in second.items() if v}
    if recomputed:
        raise SystemExit(f"[pipeline] the rerun with nothing changed recomputed {recomputed}")
    print(f"[pipeline] no-op rerun: {noop_s:.1f} s, nothing recomputed", flush=True)
    out = {"smoke_run_s": round(smoke_s, 2), "noop_rerun_s": round(noop_s, 2), "noop_vs_smoke": round(noop_s / smoke_s, 4),
           "partitions": args.partitions, "materialized": {k: sorted(v) for k, v in first.items()},
           "workdir": str(tmp), "targets": TARGETS}
    return finish(out, TARGETS, at_most=("noop_vs_smoke",))


if __name__ == "__main__":
    main(sys.argv[1:])
