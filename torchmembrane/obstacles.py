"""Obstacle points (filament barbed ends) as tensor buffers that follow the module."""
from __future__ import annotations

import torch
from torch import nn

from . import _checks


class Obstacles(nn.Module):
    """Obstacle points F_i (nm) with a mask of the tethered ones (paper section 2).

    The points and the mask are buffers: they follow ``.to(device, dtype)`` (the mask
    stays bool), are saved in the state dict and carry no gradient.  A scene moves them
    with :meth:`move_to` and breaks tethers with :meth:`untether`.

    Args:
        points: (M, 3) positions in nm, finite.  A tensor keeps its dtype and device
            unless ``dtype``/``device`` are given; anything else becomes float64.
        tethered: (M,) bool mask of the tethered obstacles; default none tethered.
        dtype, device: of the buffers.
    """

    def __init__(self, points, tethered=None, *, dtype: torch.dtype | None = None,
                 device: torch.device | str | None = None):
        super().__init__()
        if dtype is not None:
            _checks.float_dtype("dtype", dtype)
        if not isinstance(points, torch.Tensor):
            points = torch.as_tensor(points, dtype=dtype or torch.float64)
        points = points.detach().to(device=device, dtype=dtype or points.dtype).clone()
        _checks.finite_tensor("points", points, (-1, 3))
        self.register_buffer("points", points)
        if tethered is None:
            tethered = torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
        self.register_buffer("tethered", self._mask("tethered", tethered).clone())

    def __len__(self) -> int:
        return self.points.shape[0]

    def _mask(self, name: str, mask) -> torch.Tensor:
        mask = torch.as_tensor(mask, device=self.points.device)
        if mask.dtype != torch.bool:
            raise TypeError(f"{name} must be a bool mask, got dtype {mask.dtype}")
        if mask.shape != (self.points.shape[0],):
            raise ValueError(f"{name} must have shape ({self.points.shape[0]},), one entry per obstacle, got {tuple(mask.shape)}")
        return mask

    def move_to(self, points: torch.Tensor) -> None:
        """Set new positions (M, 3) for the same M obstacles (same device and dtype)."""
        _checks.finite_tensor("points", points, (len(self), 3))
        _checks.same_device_dtype("points", points, self.points)
        self.points.copy_(points.detach())

    def untether(self, mask) -> None:
        """Break the tethers of the obstacles where ``mask`` (M,) is True (others unchanged)."""
        self.tethered &= ~self._mask("mask", mask)

    def extra_repr(self) -> str:
        return f"M={len(self)}, tethered={int(self.tethered.sum())}"
