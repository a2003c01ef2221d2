"""Obstacle points (filament barbed ends) as tensor buffers that follow the module, in any number."""
from __future__ import annotations

import torch
from torch import nn

from . import _checks


class Obstacles(nn.Module):
    """Obstacle points F_i (nm) with a mask of the tethered ones (paper section 2).

    Buffers (they follow ``.to(device, dtype)``, carry no gradient; M may change from step
    to step, see :meth:`replace` and :meth:`append`):

        points   (M, 3) positions in nm
        tethered (M,) bool, the tethered ones
        ids      (M,) int64, a label that stays with an obstacle when others come and go
        f_max    (M,) its own tether rupture force in pN, NaN where the scene-wide one holds

    Positions wrap in x: an obstacle at x and at x + x_max is the same obstacle.

    Args:
        points: (M, 3) positions in nm, finite.  A tensor keeps its dtype and device
            unless ``dtype``/``device`` are given; anything else becomes float64.
        tethered: (M,) bool mask of the tethered obstacles; default none tethered.
        ids: (M,) integer labels; default 0 .. M - 1.
        f_max: (M,) per-obstacle rupture forces (pN, NaN: the scene's); default all NaN.
        dtype, device: of the buffers.
    """

    def __init__(self, points, tethered=None, *, ids=None, f_max=None, dtype: torch.dtype | None = None,
                 device: torch.device | str | None = None):
        super().__init__()
        if dtype is not None:
            _checks.float_dtype("dtype", dtype)
        if not isinstance(points, torch.Tensor):
            points = torch.as_tensor(points, dtype=dtype or torch.float64)
        points = points.detach().to(device=device, dtype=dtype or points.dtype).clone()
        _checks.finite_tensor("points", points, (-1, 3))
        self.register_buffer("points", points)
        self.register_buffer("tethered", torch.zeros(0, dtype=torch.bool, device=points.device))
        self.register_buffer("ids", torch.zeros(0, dtype=torch.int64, device=points.device))
        self.register_buffer("f_max", torch.zeros(0, dtype=points.dtype, device=points.device))
        self.replace(points, tethered, ids=ids, f_max=f_max)

    def __len__(self) -> int:
        return self.points.shape[0]

    def _mask(self, name: str, mask, m: int | None = None) -> torch.Tensor:
        m = self.points.shape[0] if m is None else m
        mask = torch.as_tensor(mask, device=self.points.device)
        if mask.dtype != torch.bool:
            raise TypeError(f"{name} must be a bool mask, got dtype {mask.dtype}")
        if mask.shape != (m,):
            raise ValueError(f"{name} must have shape ({m},), one entry per obstacle, got {tuple(mask.shape)}")
        return mask

    def replace(self, points: torch.Tensor, tethered=None, *, ids=None, f_max=None) -> None:
        """Replace all buffers by M' obstacles (M' may differ from M); defaults as in the constructor."""
        points = points.detach().to(self.points)
        _checks.finite_tensor("points", points, (-1, 3))
        m = points.shape[0]
        dev = points.device
        tethered = torch.zeros(m, dtype=torch.bool, device=dev) if tethered is None else self._mask("tethered", tethered, m)
        ids = torch.arange(m, device=dev) if ids is None else torch.as_tensor(ids, dtype=torch.int64, device=dev)
        f_max = torch.full((m,), float("nan"), dtype=points.dtype, device=dev) if f_max is None else \
            torch.as_tensor(f_max, dtype=points.dtype, device=dev)
        for name, value in (("ids", ids), ("f_max", f_max)):
            if value.shape != (m,):
                raise ValueError(f"{name} must have shape ({m},), one entry per obstacle, got {tuple(value.shape)}")
        self.points, self.tethered = points.clone(), tethered.clone()
        self.ids, self.f_max = ids.clone(), f_max.clone()

    def append(self, points: torch.Tensor, tethered=None, *, ids=None, f_max=None) -> None:
        """Add K obstacles (K, 3) at the end; ids default to max(ids) + 1 .. (new labels)."""
        points = points.detach().to(self.points)
        k = points.shape[0]
        start = int(self.ids.max()) + 1 if len(self) else 0
        ids = torch.arange(start, start + k, device=self.points.device) if ids is None else ids
        new = Obstacles(points, tethered, ids=ids, f_max=f_max, dtype=self.points.dtype, device=self.points.device)
        self.replace(torch.cat([self.points, new.points]), torch.cat([self.tethered, new.tethered]),
                     ids=torch.cat([self.ids, new.ids]), f_max=torch.cat([self.f_max, new.f_max]))

    def move_to(self, points: torch.Tensor) -> None:
        """Set new positions (M, 3) for the same M obstacles (same device and dtype)."""
        _checks.finite_tensor("points", points, (len(self), 3))
        _checks.same_device_dtype("points", points, self.points)
        self.points.copy_(points.detach())

    def untether(self, mask) -> None:
        """Break the tethers of the obstacles where ``mask`` (M,) is True (others unchanged)."""
        self.tethered &= ~self._mask("mask", mask)

    def state(self) -> dict[str, torch.Tensor]:
        """The buffers as a dict of detached CPU copies (for a checkpoint)."""
        return {name: getattr(self, name).detach().cpu().clone() for name in ("points", "tethered", "ids", "f_max")}

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state` (any M), onto this module's device and dtype."""
        self.replace(state["points"].to(self.points), state["tethered"], ids=state["ids"], f_max=state["f_max"])

    def extra_repr(self) -> str:
        return f"M={len(self)}, tethered={int(self.tethered.sum())}"
