"""Integrity of a DPA dataset on disk: what must hold before anything trains or retrieves from it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from maptca.data.dpa import load_dpa, read_columns, read_dpa_meta
from maptca.data.features import DONE, NUMERIC, REWARD
from maptca.sim.robot import ARMS
from maptca.sim.tasks import PRIMITIVE_ACTIONS

STATS = ("mean", "std", "min", "max")
STD_EPS_FACTOR = 64   # float32 epsilons of E[x^2] that lerobot's stored variance may be off by


def check_dpa(root: str | Path, expected_pairs: list[tuple[str, str]] | None = None,
              rtol: float = 1e-3, atol: float = 1e-4) -> list[str]:
    """Every problem found in the DPA at `root` (empty when it is sound).

    Checked: lerobot loads it; the DPA metadata is there and agrees with lerobot's episodes; every PA of
    Table I and both arms (and every pair of `expected_pairs`) have episodes; no NaN or infinity in any
    numeric feature; lerobot's stored stats match stats recomputed from the data; every episode ends done, on
    a rewarded (successful) step.
    """
    try:
        ds = load_dpa(root)
        meta, rows = read_dpa_meta(root)
    except Exception as e:  # noqa: BLE001 - any failure to load is the finding
        return [f"the dataset at {root} does not load with lerobot: {type(e).__name__}: {e}"]
    problems: list[str] = []
    if len(rows) != ds.num_episodes:
        problems.append(f"meta/dpa_episodes.parquet lists {len(rows)} episodes; lerobot has {ds.num_episodes}")
    pairs = {(r["pa"], r["arm"]) for r in rows}
    missing_pa = [p for p in PRIMITIVE_ACTIONS if p not in {pa for pa, _ in pairs}]
    if missing_pa:
        problems.append(f"no episode of PA(s) {missing_pa}")
    missing_arm = [a for a in ARMS if a not in {arm for _, arm in pairs}]
    if missing_arm:
        problems.append(f"no episode of arm(s) {missing_arm}")
    missing_pairs = sorted(set(expected_pairs or ()) - pairs)
    if missing_pairs:
        problems.append(f"no episode of (PA, arm) pair(s) {missing_pairs}")

    data = read_columns(ds, "episode_index", *NUMERIC)
    columns = {k: np.asarray(data[k], dtype=np.float64).reshape(len(data[k]), -1) for k in NUMERIC}
    for key, x in columns.items():
        bad = ~np.isfinite(x)
        if bad.any():
            rows_bad, cols_bad = np.nonzero(bad)
            problems.append(f"feature {key!r} has {int(bad.sum())} non-finite values (first at frame "
                            f"{int(rows_bad[0])}, dim {int(cols_bad[0])})")
    for key, x in columns.items():
        stored = ds.meta.stats.get(key)
        if stored is None:
            problems.append(f"meta/stats.json has no stats for {key!r}")
            continue
        for stat in STATS:
            want = getattr(np, stat)(x, axis=0)
            have = np.asarray(stored[stat], dtype=np.float64).reshape(-1)
            if stat == "std" and have.shape == want.shape:
                # lerobot computes the variance as E[x^2] - E[x]^2 in float32: for a nearly constant feature far
                # from zero that loses digits, by up to a few float32 epsilons of E[x^2]; compare variances so
                # within that bound, and far tighter than any real change of the data
                var_tol = STD_EPS_FACTOR * np.finfo(np.float32).eps * np.mean(x ** 2, axis=0) + atol ** 2
                ok = np.all(np.abs(have ** 2 - want ** 2) <= var_tol + rtol * want ** 2)
            else:
                ok = have.shape == want.shape and np.allclose(have, want, rtol=rtol, atol=atol)
            if not ok:
                worst = _worst(have, want)
                problems.append(f"stats of {key!r}: stored {stat} does not match the data ({worst})")

    episode = data["episode_index"].reshape(-1)
    done, reward = columns[DONE][:, 0] > 0.5, columns[REWARD][:, 0]
    ends = np.flatnonzero(np.diff(episode, append=-1) != 0)   # last frame of each episode
    if not np.array_equal(np.flatnonzero(done), ends):
        problems.append(f"{DONE!r} is not true exactly on the last frame of each episode")
    unrewarded = [int(episode[i]) for i in ends if reward[i] < 1.0]
    if unrewarded:
        problems.append(f"episodes {unrewarded[:10]} do not end on a successful (rewarded) step")
    return problems


def _worst(have: np.ndarray, want: np.ndarray) -> str:
    if have.shape != want.shape:
        return f"shape {have.shape} vs {want.shape}"
    i = int(np.argmax(np.abs(have - want)))
    return f"dim {i}: stored {have[i]:.6g}, data {want[i]:.6g}"
