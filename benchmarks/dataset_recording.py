"""Dataset recording throughput: PA demos recorded into the LeRobot DPA vs. the same demos only simulated.

Runs the same recording jobs (same sessions, same seeds, so the very same episodes) twice per round:
  (a) simulate only: the scripted operator in the worker pool, demos discarded;
  (b) record: the same, with the caller writing every successful demo into a LeRobot dataset (lerobot's
      ``add_frame`` / ``save_episode`` / ``finalize``, the DPA metadata, the atomic swap).
Both count the frames of the successful demos (the frames that end up in the dataset), so
``recording_vs_sim`` = frames/s recorded divided by frames/s simulated. Rounds interleave (a) and (b) and the
medians are compared, because these machines are shared and noisy. The last line is one JSON object.

    python -m benchmarks.dataset_recording [--quick] [--rounds-per-run 2] [--workers 2]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from maptca.data.collect import collect_demos, recording_jobs
from maptca.data.dpa import write_dpa
from maptca.torch_compat import ensure_torchvision_importable
from benchmarks.report import finish

TARGETS = {"recording_vs_sim": 0.7}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short run (< 60 s)")
    ap.add_argument("--rounds-per-run", type=int, default=None, help="recording rounds per measurement")
    ap.add_argument("--repeats", type=int, default=None, help="measurements of each kind")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    rounds = args.rounds_per_run or (1 if args.quick else 3)
    repeats = args.repeats or (1 if args.quick else 3)
    jobs = recording_jobs(rounds, seed=100)
    print(f"[dataset_recording] {len(jobs)} sessions per measurement, {args.workers} workers, {repeats} repeats",
          flush=True)

    # a recording process imports lerobot (and torch) once; that one-off import is not a per-frame cost
    ensure_torchvision_importable()
    import lerobot.datasets.lerobot_dataset  # noqa: F401

    sim_rates, rec_rates, frames = [], [], 0
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            t0 = time.perf_counter()
            frames = sum(d.length for d in collect_demos(jobs, workers=args.workers, progress=False) if d.success)
            t_sim = time.perf_counter() - t0
            t0 = time.perf_counter()
            summary = write_dpa(collect_demos(jobs, workers=args.workers, progress=False),
                                Path(tmp) / f"run{r}", "bench/dpa", fps=25)
            t_rec = time.perf_counter() - t0
            if summary.total_frames != frames:
                raise RuntimeError(f"recorded {summary.total_frames} frames but simulated {frames}: not the same episodes")
            sim_rates.append(frames / t_sim)
            rec_rates.append(frames / t_rec)
            print(f"[dataset_recording] repeat {r + 1}/{repeats}: {frames} frames, simulate {t_sim:.1f} s "
                  f"({sim_rates[-1]:.0f} frames/s), record {t_rec:.1f} s ({rec_rates[-1]:.0f} frames/s), "
                  f"ratio {rec_rates[-1] / sim_rates[-1]:.3f}", flush=True)
    sim, rec = statistics.median(sim_rates), statistics.median(rec_rates)
    out = {"recording_vs_sim": round(rec / sim, 4), "recorded_frames_per_s": round(rec, 1),
           "simulated_frames_per_s": round(sim, 1), "frames_per_measurement": frames,
           "sessions_per_measurement": len(jobs), "episodes_per_measurement": summary.total_episodes,
           "workers": args.workers, "repeats": repeats, "targets": TARGETS}
    return finish(out, TARGETS)


if __name__ == "__main__":
    main(sys.argv[1:])
