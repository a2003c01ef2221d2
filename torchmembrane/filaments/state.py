"""Actin filaments (paper section 5.2) as tensor buffers that follow the module, in any number.

Shape legend: F filaments, K filaments added at once.

A filament is an immobile rigid rod: its barbed end F_i (nm) and its unit direction f_i,
pointing from the rod towards the barbed end (the way it grows).  Its status is one of
TETHERED (I_t), UNTETHERED (I_u) or CAPPED (I_c); ``ids`` label filaments for good, and
``parents`` and ``birth`` record the branching tree.  Rows are only ever appended: a
capped filament keeps its row.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .. import _checks

TETHERED, UNTETHERED, CAPPED = 0, 1, 2
STATUS_NAMES = {TETHERED: "tethered", UNTETHERED: "untethered", CAPPED: "capped"}

BUFFERS = ("ends", "directions", "status", "ids", "parents", "birth")


def _shape_error(name: str, want: tuple, got: tuple) -> ValueError:
    shown = "(" + ", ".join(map(str, want)) + ("," if len(want) == 1 else "") + ")"
    return ValueError(f"{name} must have shape {shown}, one per filament, got {tuple(got)}")


def _as_float(value, like: torch.Tensor) -> torch.Tensor:
    """A tensor keeps its values until it is moved to ``like``; anything else is read in like's dtype."""
    if isinstance(value, torch.Tensor):
        return value.detach().to(device=like.device, dtype=like.dtype)
    return torch.as_tensor(value, dtype=like.dtype, device=like.device)


def _rows(name: str, value, f: int, like: torch.Tensor, integer: bool) -> torch.Tensor:
    """``value`` as F rows on ``like``'s device: (F,) int64 or (F,) of like's dtype; a scalar is repeated."""
    if integer:
        value = torch.as_tensor(value, device=like.device)
        if value.dtype.is_floating_point or value.dtype.is_complex or value.dtype == torch.bool:
            raise TypeError(f"{name} must hold integers, got dtype {value.dtype}")
        value = value.to(torch.int64)
    else:
        value = _as_float(value, like)
    if value.dim() == 0:
        value = value.expand(f)
    if value.shape != (f,):
        raise _shape_error(name, (f,), value.shape)
    return value.clone()


def _directions(directions, f: int, like: torch.Tensor, normalise: bool = True) -> torch.Tensor:
    """(F, 3) unit directions: finite, non-zero, normalised (or kept as they are, for a checkpoint)."""
    directions = _as_float(directions, like)
    if directions.shape != (f, 3):
        raise _shape_error("directions", (f, 3), directions.shape)
    _checks.finite_tensor("directions", directions)
    norms = torch.linalg.vector_norm(directions, dim=-1, keepdim=True)  # (F, 1)
    if f and not bool((norms > 0).all()):
        row = int(torch.nonzero(norms[:, 0] == 0)[0])
        raise ValueError(f"directions must be non-zero vectors, got a zero vector in row {row}")
    return directions / norms if normalise else directions.clone()


def validated(ends, directions, status=None, *, ids=None, parents=None, birth=None, first_id: int = 0,
              normalise: bool = True) -> dict[str, torch.Tensor]:
    """The six buffers of F filaments, checked, on ``ends``' dtype and device.

    Defaults: status UNTETHERED, ids ``first_id .. first_id + F - 1``, parents -1, birth 0.
    ``normalise=False`` keeps the directions bit for bit (a checkpoint's are unit already).
    """
    _checks.finite_tensor("ends", ends, (-1, 3))
    _checks.float_dtype("ends' dtype", ends.dtype)
    f = ends.shape[0]
    out = {"ends": ends.detach().clone(), "directions": _directions(directions, f, ends, normalise)}
    status = _rows("status", UNTETHERED if status is None else status, f, ends, integer=True)
    if f and not bool(((status >= TETHERED) & (status <= CAPPED)).all()):
        shown = sorted(set(status.tolist()))
        raise ValueError(f"status must be TETHERED (0), UNTETHERED (1) or CAPPED (2), got {shown}")
    out["status"] = status.to(torch.int8)
    ids = torch.arange(first_id, first_id + f, device=ends.device) if ids is None else ids
    out["ids"] = _rows("ids", ids, f, ends, integer=True)
    if torch.unique(out["ids"]).numel() != f:
        raise ValueError("ids must be unique, got a repeated id")
    out["parents"] = _rows("parents", -1 if parents is None else parents, f, ends, integer=True)
    if f and not bool((out["parents"] >= -1).all()):
        raise ValueError("parents must be filament ids or -1 (an initial filament)")
    out["birth"] = _rows("birth", 0.0 if birth is None else birth, f, ends, integer=False)
    _checks.finite_tensor("birth", out["birth"])
    return out


class Filaments(nn.Module):
    """Barbed ends, directions and status of F actin filaments (paper section 5.2).

    Buffers (they follow ``.to(device, dtype)``, carry no gradient; F grows by
    :meth:`append`, one row per branching event):

        ends       (F, 3) barbed-end positions F_i, nm
        directions (F, 3) unit directions f_i (the growth direction)
        status     (F,) int8: TETHERED = 0, UNTETHERED = 1, CAPPED = 2
        ids        (F,) int64 labels, unique, kept for good
        parents    (F,) int64 id of the mother filament, -1 for an initial one
        birth      (F,) time of birth, s (0 for the initial ones by default)

    Positions are periodic in x with the scene's x_max (:meth:`wrap`).

    Args:
        ends: (F, 3) barbed ends in nm, finite, F >= 1.  A tensor keeps its dtype and device
            unless ``dtype``/``device`` are given; anything else becomes float64.
        directions: (F, 3) finite, non-zero; normalised here.
        status: (F,) integers in {0, 1, 2} or one for all; default UNTETHERED.
        ids: (F,) unique integers; default 0 .. F - 1.
        parents: (F,) mother ids or -1; default -1.
        birth: (F,) seconds or one for all; default 0.
        dtype, device: of the buffers (float32 or float64).
    """

    def __init__(self, ends, directions, status=None, *, ids=None, parents=None, birth=None,
                 dtype: torch.dtype | None = None, device: torch.device | str | None = None):
        super().__init__()
        if dtype is not None:
            _checks.float_dtype("dtype", dtype)
        if not isinstance(ends, torch.Tensor):
            ends = torch.as_tensor(ends, dtype=dtype or torch.float64)
        ends = ends.detach().to(device=device, dtype=dtype or ends.dtype)
        buffers = self._nonempty(validated(ends, directions, status, ids=ids, parents=parents, birth=birth))
        for name in BUFFERS:
            self.register_buffer(name, buffers[name])

    @staticmethod
    def _nonempty(buffers: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if buffers["ends"].shape[0] == 0:
            raise ValueError("ends must hold at least one filament, got shape (0, 3)")
        return buffers

    def _set(self, buffers: dict[str, torch.Tensor]) -> None:
        for name in BUFFERS:
            setattr(self, name, buffers[name])

    def __len__(self) -> int:
        return self.ends.shape[0]

    # ------------------------------------------------------------------ status masks (F,) bool
    @property
    def tethered(self) -> torch.Tensor:
        return self.status == TETHERED

    @property
    def untethered(self) -> torch.Tensor:
        return self.status == UNTETHERED

    @property
    def capped(self) -> torch.Tensor:
        return self.status == CAPPED

    @property
    def uncapped(self) -> torch.Tensor:
        """Tethered or untethered: I_t u I_u, the filaments that grow."""
        return self.status != CAPPED

    # ------------------------------------------------------------------ changes
    def append(self, ends: torch.Tensor, directions, status=None, *, ids=None, parents=None, birth=None) -> None:
        """Add K filaments as rows at the end (K = 0: nothing); ids default to max(ids) + 1 .. .

        ``ends`` (K, 3) and ``directions`` (K, 3) are moved to this module's dtype and device;
        status and birth may be one value for all K.
        """
        ends = _as_float(ends, self.ends)
        new = validated(ends, directions, status, ids=ids, parents=parents, birth=birth,
                        first_id=int(self.ids.max()) + 1)
        if new["ends"].shape[0] == 0:
            return
        if ids is not None and bool(torch.isin(new["ids"], self.ids).any()):
            raise ValueError("ids must be unique, got an id that an existing filament has")
        self._set({name: torch.cat([getattr(self, name), new[name]]) for name in BUFFERS})

    def wrap(self, x_max: float) -> None:
        """Map every end's x into [0, x_max) (periodic boundary in x), in place."""
        x_max = _checks.positive("x_max", x_max)
        x = torch.remainder(self.ends[:, 0], x_max)  # (F,) in [0, x_max], x_max itself by rounding
        self.ends[:, 0] = torch.where(x >= x_max, x - x_max, x)

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict[str, torch.Tensor]:
        """The buffers as a dict of detached CPU copies (for a checkpoint)."""
        return {name: getattr(self, name).detach().cpu().clone() for name in BUFFERS}

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state` (any F >= 1) onto this module's device and dtype, bit for bit."""
        ends = torch.as_tensor(state["ends"]).to(self.ends)
        self._set(self._nonempty(validated(ends, state["directions"], state["status"], ids=state["ids"],
                                           parents=state["parents"], birth=state["birth"], normalise=False)))

    def extra_repr(self) -> str:
        counts = torch.bincount(self.status.long(), minlength=3).tolist()
        return f"F={len(self)}, " + ", ".join(f"{STATUS_NAMES[k]}={counts[k]}" for k in STATUS_NAMES)


# ---------------------------------------------------------------------- angles of the directions
def mean_azimuth(directions: torch.Tensor, uncapped: torch.Tensor) -> torch.Tensor:
    """Mean azimuth omega of the uncapped filaments in the (y, z) plane (paper eq. 9), radians.

        omega_i = arcsin(f_iz / sqrt(f_iy^2 + f_iz^2)) = atan2(f_iz, |f_iy|),  i in I_t u I_u,
        omega   = mean_i omega_i,

    so that d = (0, cos omega, sin omega).  A filament along x (f_y = f_z = 0) has no azimuth
    and is left out; with none left, omega = 0 (d = +y).

    Args:
        directions: (F, 3) unit directions.
        uncapped: (F,) bool mask, I_t u I_u.
    Returns:
        a 0-dim tensor in [-pi/2, pi/2].
    """
    fy, fz = directions[:, 1], directions[:, 2]
    counted = uncapped & ((fy != 0) | (fz != 0))  # (F,)
    omega = torch.atan2(fz, fy.abs())  # (F,) the arcsin form without its 0/0
    n = counted.sum()
    return torch.where(n > 0, (omega * counted).sum() / n.clamp_min(1), omega.new_zeros(()))


def orientation_angles(directions: torch.Tensor) -> torch.Tensor:
    """Signed angle in the (x, y) plane from +y (the protrusion direction) to each direction, degrees.

        theta_i = atan2(f_ix, f_iy) * 180 / pi  in (-180, 180]:

    0 along +y, +90 along +x, -90 along -x; |theta| > 90 points backwards (-y).  A direction
    along z (f_x = f_y = 0) has no angle in the plane: NaN.

    Args:
        directions: (F, 3).
    Returns:
        (F,) degrees.
    """
    fx, fy = directions[:, 0], directions[:, 1]
    theta = torch.rad2deg(torch.atan2(fx, fy))
    return torch.where((fx == 0) & (fy == 0), math.nan, theta)
