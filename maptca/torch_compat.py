"""Makes ``torchvision`` importable next to a CPU-only torch (the one place this is done).

The only torchvision built for torch 2.13 is CUDA-linked; on a CPU torch its C++ ops fail to load and
``import torchvision`` raises ``RuntimeError: operator torchvision::nms does not exist``, which also breaks
``transformers``, ``sentence-transformers`` and ``lerobot``. Declaring the two op schemas torchvision looks up
at import time lets it import in pure-Python mode; only its detection ops (which this project never calls)
fail if used. Where the real ops loaded, nothing is changed.
"""

from __future__ import annotations

import torch

_LIBRARY = None   # the schema registration lives as long as this reference


def ensure_torchvision_importable() -> None:
    """Registers stub schemas for ``torchvision::nms`` and ``qnms`` when torchvision's C++ ops are missing."""
    global _LIBRARY
    if _LIBRARY is not None or _has_op("nms"):
        return
    lib = torch.library.Library("torchvision", "DEF")
    lib.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    lib.define("qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    _LIBRARY = lib


def _has_op(name: str) -> bool:
    try:
        getattr(torch.ops.torchvision, name)
        return True
    except (AttributeError, RuntimeError):
        return False
