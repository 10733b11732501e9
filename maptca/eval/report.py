"""Table II: per LH task, the success of the PAs the paper reports, X/N per method, with Wilson intervals.

A column of the table is one PA of the task (e.g. "Grasp fruit"); it is performed by one arm or by both (in
LH#1 each arm grasps one fruit), and an episode counts for the column when every plan step of that PA
succeeded (both arms' for a two-arm column); per arm counts are kept too (the paper's colours). A step counts
as the env's success predicate latched it in plan order (`maptca.eval.rollout`).

Two averages: ``table_average``, the paper's (the mean of the table's cells: 86.75 % for MAP-TCA over LH#1-4),
and ``average_pa_success``, the mean over every step of the plan (including PAs the table leaves out).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

METHODS = ("DA-MAT", "TCA", "MAP-TCA")   # the paper's row order
Z95 = 1.959964


@dataclass(frozen=True)
class Column:
    """One column of Table II: a PA on some bodies (the plan steps ``*/pa/body`` for body in `bodies`)."""

    label: str
    pa: str
    bodies: tuple[str, ...]

    def keys(self, plan_keys: Sequence[str]) -> list[str]:
        return [k for k in plan_keys if k.split("/")[1] == self.pa and k.split("/")[2] in self.bodies]


_FRUIT = ("obj_a", "obj_b")
# the paper's columns per task (LH#4's "Grasp plate" is our tray being pushed to the serving zone: the tray is
# what the left hand takes hold of and slides)
TABLE_COLUMNS: dict[str, tuple[Column, ...]] = {
    "lh1": (Column("Grasp fruit", "grasp", _FRUIT), Column("Lift fruit", "lift", _FRUIT),
            Column("Move fruit", "move", _FRUIT), Column("Release fruit", "release", _FRUIT)),
    "lh2": (Column("Grasp objects", "grasp", _FRUIT), Column("Lift objects", "lift", _FRUIT),
            Column("Release objects", "release", _FRUIT), Column("Push drawer", "push", ("drawer",))),
    "lh3": (Column("Grasp objects", "grasp", ("kettle", "cup")), Column("Lift objects", "lift", ("kettle", "cup")),
            Column("Tilt kettle", "tilt", ("kettle",)), Column("Hold cup", "hold", ("cup",))),
    "lh4": (Column("Grasping fruit", "grasp", _FRUIT), Column("Lifting fruit", "lift", _FRUIT),
            Column("Grasp plate (push tray)", "push", ("tray",)), Column("Move fruit", "move", _FRUIT)),
}
# the paper's table, for the comparison rows: successes out of 25 per column (None: "Fail")
PAPER_TABLE: dict[str, dict[str, tuple[int | None, ...]]] = {
    "lh1": {"DA-MAT": (21, 19, 17, 14), "TCA": (25, 24, 21, 20), "MAP-TCA": (25, 24, 20, 19)},
    "lh2": {"DA-MAT": (18, 16, 13, 10), "TCA": (23, 24, 22, 19), "MAP-TCA": (24, 22, 23, 18)},
    "lh3": {"DA-MAT": (17, 16, 12, 15), "TCA": (24, 23, 20, 20), "MAP-TCA": (24, 23, 21, 20)},
    "lh4": {"DA-MAT": (20, 10, 23, 6), "TCA": (24, 23, 24, 15), "MAP-TCA": (24, 22, 24, 14)},
    "lh1_unseen": {"DA-MAT": (None,) * 4, "TCA": (None,) * 4, "MAP-TCA": (22, 17, 13, 12)},
    "lh2_unseen": {"DA-MAT": (None,) * 4, "TCA": (None,) * 4, "MAP-TCA": (20, 19, 14, 14)},
}
PAPER_N = 25


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % by default)."""
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"wilson needs 0 <= successes <= n and n >= 1; got successes={successes}, n={n}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _rate(k: int, n: int) -> dict:
    lo, hi = wilson(k, n)
    return {"success": int(k), "n": int(n), "rate": k / n, "ci95": [round(lo, 4), round(hi, 4)]}


def columns_of(partition: str) -> tuple[Column, ...]:
    task = partition.split("_")[0]
    if task not in TABLE_COLUMNS:
        raise ValueError(f"Table II has no columns for partition {partition!r}; known tasks: {sorted(TABLE_COLUMNS)}")
    return TABLE_COLUMNS[task]


def method_report(plan_keys: Sequence[str], done: np.ndarray, partition: str) -> dict:
    """One method on one partition: per plan step and per Table II column, X/N with its interval; averages.

    `done` is (episodes, steps) bool in the order of `plan_keys`."""
    done = np.asarray(done, bool)
    if done.ndim != 2 or done.shape[1] != len(plan_keys) or done.shape[0] < 1:
        raise ValueError(f"done must be (episodes >= 1, {len(plan_keys)}) for plan keys {list(plan_keys)}; "
                         f"got shape {done.shape}")
    n = done.shape[0]
    idx = {k: i for i, k in enumerate(plan_keys)}
    steps = {k: _rate(int(done[:, i].sum()), n) for k, i in idx.items()}
    cols = {}
    for c in columns_of(partition):
        keys = c.keys(plan_keys)
        if not keys:
            raise ValueError(f"the plan of {partition} has no step for the column {c.label!r} (keys {list(plan_keys)})")
        all_ok = done[:, [idx[k] for k in keys]].all(axis=1)
        per_arm = {}
        for arm in ("left", "right"):
            arm_keys = [k for k in keys if k.startswith(f"{arm}/")]
            if arm_keys:
                per_arm[arm] = int(done[:, [idx[k] for k in arm_keys]].all(axis=1).sum())
        cols[c.label] = {**_rate(int(all_ok.sum()), n), "arms": sorted(per_arm), "per_arm": per_arm}
    table_k = sum(v["success"] for v in cols.values())
    return {"episodes": n, "steps": steps, "columns": cols,
            "table_average": table_k / (n * len(cols)),
            "average_pa_success": float(done.mean()), "task_success": float(done.all(axis=1).mean())}


def table_ii(reports: Mapping[str, Mapping[str, dict]]) -> dict:
    """Assembles Table II from ``{partition: {method: method_report}}``: per partition its columns and per
    method the X/N cells, plus the averages over LH#1-4 and over the unseen-object conditions, next to the
    paper's."""
    out = {"methods": list(METHODS), "partitions": {}, "averages": {}}
    for partition, by_method in reports.items():
        cols = [c.label for c in columns_of(partition)]
        paper = PAPER_TABLE.get(partition, {})
        out["partitions"][partition] = {
            "columns": cols,
            "cells": {m: [by_method[m]["columns"][c] for c in cols] for m in METHODS if m in by_method},
            "table_average": {m: by_method[m]["table_average"] for m in METHODS if m in by_method},
            "paper": {m: list(v) for m, v in paper.items()},
            # reports written before the count existed had none to report
            "sim_unstable": {m: int(by_method[m].get("sim_unstable_episodes", 0)) for m in METHODS if m in by_method},
        }
    for group, parts in (("LH#1-4", ("lh1", "lh2", "lh3", "lh4")), ("unseen", ("lh1_unseen", "lh2_unseen"))):
        present = [p for p in parts if p in reports]
        if not present:
            continue
        avg = {}
        for m in METHODS:
            rows = [reports[p][m] for p in present if m in reports[p]]
            if len(rows) == len(present):
                avg[m] = float(np.mean([r["table_average"] for r in rows]))
        paper = {}
        for m in METHODS:
            cells = [x for p in present for x in PAPER_TABLE[p][m]]
            paper[m] = None if any(x is None for x in cells) else sum(cells) / (PAPER_N * len(cells))
        out["averages"][group] = {"partitions": present, "ours": avg, "paper": paper}
    return out


def _cell(c: dict) -> str:
    arms = c.get("per_arm", {})
    detail = f" (L {arms['left']}, R {arms['right']})" if len(arms) == 2 else ""
    return f"{c['success']}/{c['n']}{detail}"


def table_markdown(table: dict) -> str:
    """Table II as markdown: one block per partition (ours, then the paper's row), then the averages."""
    lines = []
    for partition, t in table["partitions"].items():
        lines += [f"**{partition}**", "", "| method | " + " | ".join(t["columns"]) + " | average |",
                  "|---" * (len(t["columns"]) + 2) + "|"]
        for m, cells in t["cells"].items():
            lines.append(f"| {m} | " + " | ".join(_cell(c) for c in cells) + f" | {t['table_average'][m]:.1%} |")
        for m, cells in t["paper"].items():
            shown = " | ".join("Fail" if x is None else f"{x}/{PAPER_N}" for x in cells)
            lines.append(f"| paper {m} | {shown} | |")
        if any(t.get("sim_unstable", {}).values()):
            lines += ["", "Episodes cut short by an unstable simulation (counted with the PAs done by then): "
                      + ", ".join(f"{m} {n}" for m, n in t["sim_unstable"].items())]
        lines.append("")
    lines += ["| average | " + " | ".join(table["methods"]) + " | paper " + " | paper ".join(table["methods"]) + " |",
              "|---" * (2 * len(table["methods"]) + 1) + "|"]
    for group, a in table["averages"].items():
        ours = " | ".join(f"{a['ours'][m]:.1%}" if m in a["ours"] else "-" for m in table["methods"])
        paper = " | ".join("Fail" if a["paper"][m] is None else f"{a['paper'][m]:.2%}" for m in table["methods"])
        lines.append(f"| {group} | {ours} | {paper} |")
    lines += ["", "Cells: episodes in which the PA succeeded (for a two-arm PA: both arms; L/R: each arm), out of N; "
              "95 % Wilson intervals in the JSON. Average: the mean of the row's cells (the paper's metric)."]
    return "\n".join(lines)
