"""What machine a run ran on, for its MLflow tags and its summary.

A training is fixed by its seed on one kind of CPU only: torch, MKL and numpy pick kernels for the CPU's vector
instructions, their float results differ in the last bits from one instruction set to another, and the closed
loop of DAgger and the evaluation turns those bits into another policy (lh1's kept candidate: 0.935 on the
machine of 2026-12-18, 0.67 on that of 2026-12-20; docs/experiments.md, "The same graph on another machine").
Runs from two machines therefore compare as two draws, and these tags say which runs share a machine.
"""

from __future__ import annotations

import platform
from functools import lru_cache


def cpu_model(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The CPU's model name (Linux's `cpuinfo`), else what `platform` knows."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def host_tags() -> dict[str, str]:
    """`host/...` tags: the CPU, the instruction set torch's kernels use on it, and the numeric stack's versions
    (a fresh dict each call: the summaries keep theirs, so none may change the cached one)."""
    return dict(_host_items())


@lru_cache(maxsize=1)
def _host_items() -> tuple[tuple[str, str], ...]:
    import mujoco
    import numpy
    import torch

    return (("host/cpu", cpu_model()), ("host/machine", platform.machine()),
            ("host/torch_cpu_capability", torch.backends.cpu.get_cpu_capability()),
            ("host/torch", torch.__version__), ("host/numpy", numpy.__version__), ("host/mujoco", mujoco.__version__))
