"""Closed-loop inference whose result for one env does not depend on how many envs run beside it.

Torch's CPU kernels (MKL, oneDNN) choose their code path by the batch size, and the paths round differently in
the last bits. On the Xeon of 2026-12-20 a TCA policy's forward pass gave three results for the same row: at
batch 1, at batches 2-5, and at 6 and more. A closed loop turns those bits into another episode (lh2's kept
policy on the same 100 test scenes: 0.676 at batch 25, 0.706 at batch 5), so an evaluation's figure depended on
`num_envs` and on how the seeds fell into rounds, and a recording of three episodes did not replay the
evaluated ones. Running the policy on chunks of a fixed `INFERENCE_ROWS` rows (the last padded with copies of
its last row) keeps every call on one code path, and a row's result depends on that row alone.
"""

from __future__ import annotations

import torch

from maptca.policy.tca import TCAPolicy

# 32: one call for the default preset's batches (24 DAgger envs, 25 evaluation envs), on the CPU above the path
# those batches took before this module, so the figures measured before it are unchanged there. The padding
# costs little at those batches (lh2's policy, one thread: 12.7 ms a call against 10.1 at 25 rows) and more
# for a few envs (12.2 against 5.7 ms at 5 rows, 13.7 against 4.1 at one)
INFERENCE_ROWS = 32


@torch.no_grad()
def forward_fixed_rows(policy: TCAPolicy, va: torch.Tensor, progress: torch.Tensor, r_now: torch.Tensor,
                       rows: int = INFERENCE_ROWS) -> tuple[torch.Tensor, torch.Tensor]:
    """`policy(va, progress, r_now)` (the action means and values of N rows), computed `rows` rows at a time."""
    n = va.shape[0]
    if n == 0:
        raise ValueError("forward_fixed_rows needs at least one row; got va of shape "
                         f"{tuple(va.shape)}")
    pad = -n % rows
    if pad:
        va, progress, r_now = (torch.cat([x, x[-1:].expand(pad, *x.shape[1:])]) for x in (va, progress, r_now))
    means, values = zip(*(policy(va[i:i + rows], progress[i:i + rows], r_now[i:i + rows])
                          for i in range(0, n + pad, rows)))
    return torch.cat(means)[:n], torch.cat(values)[:n]
