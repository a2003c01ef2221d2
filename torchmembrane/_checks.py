"""Argument checks shared by the public constructors; every message names the argument."""
from __future__ import annotations

import math
import numbers

import torch


def positive(name: str, value, allow_zero: bool = False) -> float:
    """A finite real number > 0 (or >= 0 when ``allow_zero``)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    if value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'}, got {value}")
    return value


def finite_real(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(float(value)):
        raise ValueError(f"{name} must be a finite real number, got {value!r}")
    return float(value)


#: the dtypes the geometry is computed in; half precision overflows (an area of inf)
SUPPORTED_DTYPES = (torch.float32, torch.float64)


def float_dtype(name: str, dtype) -> torch.dtype:
    """torch.float32 or torch.float64: TypeError for a non-float, ValueError for half precision."""
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"{name} must be a floating-point torch.dtype, got {dtype!r}")
    if dtype not in SUPPORTED_DTYPES:
        raise ValueError(
            f"{name} must be torch.float32 or torch.float64, got {dtype}: half precision cannot hold "
            "the geometry (float16 overflows past 65504, so a sheet of 400 nm x 400 nm has an area of inf; "
            "bfloat16 keeps 3 significant digits)"
        )
    return dtype


def finite_tensor(name: str, tensor: torch.Tensor, shape: tuple | None = None) -> torch.Tensor:
    """A floating tensor with finite entries and, if given, a matching shape (-1: any size)."""
    if not isinstance(tensor, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
    if not tensor.dtype.is_floating_point:
        raise TypeError(f"{name} must have a floating-point dtype, got {tensor.dtype}")
    if shape is not None:
        ok = tensor.dim() == len(shape) and all(s == -1 or s == t for s, t in zip(shape, tensor.shape))
        if not ok:
            want = "(" + ", ".join("*" if s == -1 else str(s) for s in shape) + ")"
            raise ValueError(f"{name} must have shape {want}, got {tuple(tensor.shape)}")
    if not torch.isfinite(tensor).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return tensor


def same_device_dtype(name: str, tensor: torch.Tensor, reference: torch.Tensor) -> None:
    """Refuse a tensor that lives on another device or has another dtype than the module."""
    if tensor.device != reference.device:
        raise ValueError(f"{name} is on {tensor.device} but the membrane is on {reference.device}; move it with .to()")
    if tensor.dtype != reference.dtype:
        raise TypeError(f"{name} has dtype {tensor.dtype} but the membrane uses {reference.dtype}")
