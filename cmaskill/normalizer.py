"""Per-dimension min-max normaliser to [-1, 1], fitted on the training split and saved with the model.

Dimensions whose range is (near) zero keep scale 1 and are shifted to 0, so constant inputs neither
blow up nor carry information. Parameters are float32 buffers: a safetensors round trip is exact.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

RANGE_EPS = 1e-4  # below this range (in the key's units) a dimension counts as constant


class MinMaxNormalizer(nn.Module):
    """Holds, per key, ``scale`` and ``offset`` (D,) such that normalize(x) = x * scale + offset.

    normalize(key, x (..., D)) -> (..., D) in [-1, 1] on the fitted data; unnormalize inverts it.
    """

    def __init__(self) -> None:
        super().__init__()
        self.keys: list[str] = []

    def fit(self, key: str, minimum: np.ndarray, maximum: np.ndarray) -> None:
        """Set the parameters of ``key`` from per-dim min and max arrays (D,)."""
        lo = np.asarray(minimum, dtype=np.float64).reshape(-1)
        hi = np.asarray(maximum, dtype=np.float64).reshape(-1)
        if lo.shape != hi.shape or np.any(hi < lo):
            raise ValueError(f"normaliser '{key}': min/max shapes {lo.shape}/{hi.shape} or order invalid")
        span = hi - lo
        constant = span < RANGE_EPS
        scale = np.where(constant, 1.0, 2.0 / np.where(constant, 1.0, span))
        offset = np.where(constant, -lo, -1.0 - lo * scale)
        self.declare(key, lo.size)
        getattr(self, f"{key}_scale").copy_(torch.from_numpy(scale.astype(np.float32)))
        getattr(self, f"{key}_offset").copy_(torch.from_numpy(offset.astype(np.float32)))

    def declare(self, key: str, dim: int) -> None:
        """Create identity parameters for ``key`` (filled later by fit or by loading a state dict)."""
        if key in self.keys:
            return
        self.keys.append(key)
        self.register_buffer(f"{key}_scale", torch.ones(dim))
        self.register_buffer(f"{key}_offset", torch.zeros(dim))

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return x * getattr(self, f"{key}_scale") + getattr(self, f"{key}_offset")

    def unnormalize(self, key: str, y: torch.Tensor) -> torch.Tensor:
        return (y - getattr(self, f"{key}_offset")) / getattr(self, f"{key}_scale")

    def stats(self) -> Mapping[str, tuple[torch.Tensor, torch.Tensor]]:
        """{key: (scale, offset)} (views of the buffers)."""
        return {k: (getattr(self, f"{k}_scale"), getattr(self, f"{k}_offset")) for k in self.keys}
