"""Compiled kernels for the Newton step's hot loops, with the torch code as their fallback and reference.

A time step of the section 4 scene (5376 points, 768 elements of 12 control points) builds the exact
Hessian three or four times, re-parametrizes once and evaluates the energy and its gradient seven or
eight times.  In torch each of these is a few dozen batched passes over tensors of up to a million
numbers, bound by the passes, not by the arithmetic; ``kernels.c``
beside this file does the same sums in loops over one point or one element at a time, the
accumulators in registers (benchmarks/README.md, section newton, has the times):

* :func:`surface_blocks`: the closed-form surface blocks W, C and their structured 3 x 3 parts
  (optim.closed_form.surface_hessian);
* :func:`structured_element_matrices`: their element matrices sum_p Psi^T H Psi
  (optim.closed_form.StructuredBlocks.element_matrices), one unknown per control point;
* :func:`reparametrize_element_matrices`: the re-parametrization's exact Hessian, element by element
  (simulation.remesh.Reparametrizer.exact_preconditioner, metric target);
* :func:`reparametrize_objective`: the re-parametrization's regularity and shape terms with their
  gradient in (r, r_1, r_2) (simulation.remesh.local_objective), for its L-BFGS iterations;
* :func:`surface_fields` and :func:`surface_fields_vjp`: the pointwise surface fields (normal, metric,
  area element, second form, curvatures) and their backward pass, for every energy + gradient
  (geometry.fused, called by geometry.surface.geometry_from_derivatives);
* :func:`point_product` and :func:`point_product_vjp`: the basis at a few sample points (the rear boundary's
  128, the contacts) and its transpose, where torch's gather, batched product and scatter cost some
  hundred microseconds for a few thousand multiplications (geometry.fused, called by geometry.basis.Basis.evaluate).

At the first use in a process the C file is compiled with the system's C compiler
(``$CC``, else ``cc``) into a shared library under the cache folder (``$TORCHMEMBRANE_CACHE``,
else ``$XDG_CACHE_HOME/torchmembrane``, else ``~/.cache/torchmembrane``), named by a hash of the
source, the flags and the CPU, so that a library built for one CPU (``-march=native``) is never
loaded on another; the file is written under a temporary name and renamed, so processes that
compile at once (sweep workers) do not read each other's half-written files.  It is then loaded
with ctypes, which releases the GIL for the call.

Where there is no compiler, the compile fails, or ``TORCHMEMBRANE_NATIVE=off`` is set, the torch
code runs instead (one RuntimeWarning says why, when the compiler is missing or failed); so does
every call a kernel does not cover: a device other than the CPU (CUDA runs the torch code), a dtype
other than float64, more than one unknown per control point, the re-parametrization's area target.
Kernel and torch code agree to round-off (tests/test_native.py), not bitwise: the sums run in
another order.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sysconfig
import tempfile
import threading
import warnings
from pathlib import Path

import torch

ENV = "TORCHMEMBRANE_NATIVE"  # "off": always the torch code; "on" or unset: the kernel where it applies
CACHE_ENV = "TORCHMEMBRANE_CACHE"
SOURCE = Path(__file__).with_name("kernels.c")
FLAGS = ("-O3", "-std=c99", "-shared", "-fPIC")
TUNED = ("-march=native",)  # tried first; without it where the compiler does not take it
LIBS = ("-lm",)

_lock = threading.Lock()
_state: dict = {}  # "lib": the loaded library or None, "reason": why not


def enabled() -> bool:
    """Whether ``TORCHMEMBRANE_NATIVE`` allows the kernel ("on" or unset); any other value than "off" is an error."""
    value = os.environ.get(ENV, "on").strip().lower()
    if value not in ("on", "off"):
        raise ValueError(f"{ENV} must be 'on' or 'off', got {os.environ[ENV]!r}")
    return value == "on"


def cache_dir() -> Path:
    """The folder the compiled library goes to (see the module docstring)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "torchmembrane"


def _cpu_signature() -> str:
    """What -march=native compiles for: the CPU's model and flags where Linux says them, else the platform's name."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    keep = [line for line in lines if line.split(":")[0].strip() in ("model name", "flags", "Features", "CPU part")]
    return "\n".join(sorted(set(keep))) or platform.processor() or platform.machine()


def _compiler() -> str | None:
    name = os.environ.get("CC") or (sysconfig.get_config_var("CC") or "cc").split()[0]
    return shutil.which(name)


def _build(compiler: str) -> Path:
    """Compile SOURCE (cached by hash) and return the library's path; raises RuntimeError if the compiler fails."""
    source = SOURCE.read_bytes()
    folder = cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    errors = []
    for extra in (TUNED, ()):
        flags = FLAGS + extra
        key = hashlib.sha256(b"\0".join([source, " ".join(flags + LIBS).encode(), _cpu_signature().encode(),
                                         platform.machine().encode()])).hexdigest()[:16]
        target = folder / f"kernels-{key}{sysconfig.get_config_var('SHLIB_SUFFIX') or '.so'}"
        if target.exists():
            return target
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=target.name + ".", suffix=".tmp")
        os.close(fd)
        try:
            run = subprocess.run([compiler, *flags, str(SOURCE), "-o", tmp, *LIBS], capture_output=True, text=True)
            if run.returncode == 0:
                os.replace(tmp, target)
                return target
            errors.append(f"{' '.join(flags)}: {run.stderr.strip()[-500:]}")
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
    raise RuntimeError("; ".join(errors))


def library():
    """The loaded kernel library, or None (``status()`` says why); compiled at the first call in a process."""
    if not enabled():
        return None
    with _lock:
        if "lib" not in _state:
            _state["lib"], _state["reason"] = None, ""
            compiler = _compiler()
            if compiler is None:
                _state["reason"] = "no C compiler found ($CC or cc)"
            else:
                try:
                    lib = ctypes.CDLL(str(_build(compiler)))
                    fn = lib.structured_element_matrices
                    fn.restype = ctypes.c_int
                    fn.argtypes = [ctypes.c_int64] * 4 + [ctypes.c_void_p] * 4 + [ctypes.c_int64, ctypes.c_void_p,
                                   ctypes.c_void_p] * 2 + [ctypes.c_int64, ctypes.c_void_p]
                    fill = lib.surface_blocks_fill
                    fill.restype = ctypes.c_int
                    fill.argtypes = [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double] + \
                        [ctypes.c_void_p] * 6
                    mats = lib.reparametrize_element_matrices
                    mats.restype = ctypes.c_int
                    mats.argtypes = [ctypes.c_int64] * 3 + [ctypes.c_void_p] * 8 + [ctypes.c_double, ctypes.c_void_p]
                    objective = lib.reparametrize_objective
                    objective.restype = ctypes.c_double
                    objective.argtypes = [ctypes.c_int64] + [ctypes.c_void_p] * 8 + [ctypes.c_double, ctypes.c_void_p]
                    for name, pointers in (("surface_fields", 9), ("surface_fields_vjp", 10)):
                        fn = getattr(lib, name)
                        fn.restype = ctypes.c_int
                        fn.argtypes = [ctypes.c_int64] * 2 + [ctypes.c_void_p] * pointers
                    for name in ("point_product", "point_product_vjp"):
                        fn = getattr(lib, name)
                        fn.restype = ctypes.c_int
                        fn.argtypes = [ctypes.c_int64] * 2 + [ctypes.c_void_p] * 4
                    _state["lib"] = lib
                except (OSError, RuntimeError) as err:
                    _state["reason"] = f"the kernel did not build: {err}"
            if _state["lib"] is None:
                warnings.warn(f"torchmembrane: {_state['reason']}; the Hessian's element matrices use the torch "
                              f"code (slower, the same to round-off). Set {ENV}=off to silence this.",
                              RuntimeWarning, stacklevel=3)
        return _state["lib"]


def status() -> tuple[bool, str]:
    """(whether the kernel is in use, why not)."""
    if not enabled():
        return False, f"{ENV}=off"
    lib = library()
    return lib is not None, _state.get("reason", "")


def _reset() -> None:
    """Forget the loaded library, so that the next call builds or finds it again (for the tests)."""
    with _lock:
        _state.clear()


def applies(*tensors: torch.Tensor) -> bool:
    """Whether the kernels take these tensors: every one on the CPU in float64."""
    return all(t.device.type == "cpu" and t.dtype == torch.float64 for t in tensors)


def _library_for(*tensors: torch.Tensor):
    """The loaded library when the kernels take these tensors (:func:`applies`), else None."""
    return library() if applies(*tensors) else None


def structured_element_matrices(phi: torch.Tensor, directions: torch.Tensor, index: torch.Tensor, w: torch.Tensor,
                                c: torch.Tensor, scalars: dict, skews: dict, points_per_triangle: int):
    """(2E, 12, 12) the element matrices of StructuredBlocks by the kernel, or None where it does not apply.

    Args:
        phi: (6, N, 12) the basis in element order; index (N, 12); directions (C, 1, 3).
        w: (N, 6, 3, r) and c (N, r, r): the blocks' W and C.
        scalars: {(i, j): (N,)} the identity blocks, skews {(i, j): (N, 3)} the cross-product ones, each with
            its mirror (j, i) (the kernel reads the keys with i <= j).
    """
    lib = _library_for(directions, w) if directions.shape[1] == 1 else None  # one unknown per control point
    if lib is None:
        return None
    p, n, rank = points_per_triangle, c.shape[0], c.shape[1]
    e = n // (2 * p)
    f = phi.reshape(6, 2, e, p, 12)[:, :, 0].permute(1, 2, 0, 3).contiguous()  # (2, P, 6, 12): one per orientation
    v = directions[index[::p], 0].reshape(2 * e, 12, 3).contiguous()  # v_u of each element's control points

    def table(entries: dict, shape):
        keys = sorted(key for key in entries if key[0] <= key[1])
        if any(not 0 <= i < 6 for key in keys for i in key):
            raise ValueError(f"block places must be slots 0..5 of (r, r_1, r_2, r_11, r_12, r_22), got {keys}")
        if not keys:
            return 0, torch.zeros(1, 2, dtype=torch.int64), w.new_zeros((1,) + shape)
        return (len(keys), torch.tensor(keys, dtype=torch.int64),
                torch.stack([entries[key].reshape((n,) + shape[1:]) for key in keys]).contiguous())

    ns, scal_keys, scal = table(scalars, (n,))
    nk, skew_keys, skew = table(skews, (n, 3))
    w, c = w.contiguous(), c.contiguous()
    out = w.new_empty(2 * e, 12, 12)
    code = lib.structured_element_matrices(2 * e, e, p, rank, f.data_ptr(), v.data_ptr(), w.data_ptr(), c.data_ptr(),
                                           ns, scal_keys.data_ptr(), scal.data_ptr(), nk, skew_keys.data_ptr(),
                                           skew.data_ptr(), n, out.data_ptr())
    if code != 0:
        raise MemoryError("the element kernel could not allocate its workspace")
    return out


# the places the kernel fills, in sorted order: identity blocks, cross-product blocks (first slot <= second)
SURFACE_SCALARS = ((1, 1), (1, 2), (2, 2))
SURFACE_SKEWS = ((1, 2), (1, 3), (1, 4), (1, 5), (2, 3), (2, 4), (2, 5))


def surface_blocks(derivs: torch.Tensor, weights: torch.Tensor, mu_bend: float, slope, curvature):
    """optim.closed_form.surface_hessian's W, C and structured blocks by the kernel, or None where it does not apply.

    Returns (w (N, 6, 3, r), c (N, r, r), scalars, skews) with r = 8 with bending, else 4; ``scalars``
    {(i, j): (N,)} and ``skews`` {(i, j): (N, 3)} hold every place with its mirror, as StructuredBlocks keeps them.
    """
    lib = _library_for(derivs, weights, *([slope, curvature] if slope is not None else []))
    if lib is None:
        return None
    n, rank = derivs.shape[1], 8 if mu_bend != 0.0 else 4
    derivs, weights = derivs.contiguous(), weights.contiguous()
    w = derivs.new_empty(n, 6, 3, rank)
    c = derivs.new_empty(n, rank, rank)
    scal = derivs.new_empty(len(SURFACE_SCALARS), n)
    skew = derivs.new_zeros(len(SURFACE_SKEWS), n, 3)
    if slope is not None:
        slope, curvature = slope.contiguous(), curvature.contiguous()
    lib.surface_blocks_fill(n, derivs.data_ptr(), weights.data_ptr(), float(mu_bend),
                            None if slope is None else slope.data_ptr(),
                            None if curvature is None else curvature.data_ptr(),
                            w.data_ptr(), c.data_ptr(), scal.data_ptr(), skew.data_ptr())
    scalars = {}
    for (i, j), x in zip(SURFACE_SCALARS, scal):
        scalars[(i, j)] = x
        scalars[(j, i)] = x
    skews = {}
    if rank == 8:
        for (i, j), y in zip(SURFACE_SKEWS, skew):
            skews[(i, j)], skews[(j, i)] = y, -y
    return w, c, scalars, skews


def reparametrize_objective(derivs: torch.Tensor, s1: torch.Tensor, g0: torch.Tensor, w0: torch.Tensor,
                            r_old: torch.Tensor, n_old: torch.Tensor, m_old: torch.Tensor, w_old: torch.Tensor,
                            w_shape: float):
    """The re-parametrization's regularity and shape terms and their gradient in D, by the kernel.

    The sum R_local = sum_p w0 h(E, F, G) + W/2 sum_p w_old e^2 of simulation.remesh (metric target), from
    the periodic part D (3, N, 3) of r, r_1, r_2 and the frozen inputs: s1 (N,), g0 (N, 3) as (E0, F0, G0),
    w0 (N,), the old points and normals (N, 3), M (N, 3, 3) (simulation.remesh.offset_matrix) and the old
    weights (N,).  Returns (R_local (), dR/dD (3, N, 3)), or None where the kernel does not apply.
    """
    tensors = [derivs, s1, g0, w0, r_old, n_old, m_old, w_old]
    lib = _library_for(*tensors)
    if lib is None:
        return None
    tensors = [t.contiguous() for t in tensors]
    grad = derivs.new_empty(3, derivs.shape[1], 3)
    value = lib.reparametrize_objective(derivs.shape[1], *(t.data_ptr() for t in tensors), float(w_shape),
                                        grad.data_ptr())
    return derivs.new_tensor(value), grad


def reparametrize_element_matrices(phi: torch.Tensor, derivs: torch.Tensor, g0: torch.Tensor, w0: torch.Tensor,
                                   r_old: torch.Tensor, n_old: torch.Tensor, m_old: torch.Tensor, w_old: torch.Tensor,
                                   w_shape: float, points_per_triangle: int):
    """(2E, 36, 36) the element matrices of the re-parametrization's exact Hessian (metric target), or None.

    Every input in element order (optim.hessian.element_points): phi (6, N, 12); derivs (3, N, 3) r, r_1, r_2
    with their affine part; g0 (N, 3) as (E0, F0, G0); w0 (N,); the old points and normals (N, 3);
    M (N, 3, 3) (simulation.remesh.offset_matrix); the old weights (N,).  The same as
    optim.hessian.identity_element_matrices of metric_blocks (quantities = 3) plus the shape block at (r, r)
    (simulation.remesh.Reparametrizer.exact_preconditioner), to round-off.
    """
    tensors = [phi, derivs, g0, w0, r_old, n_old, m_old, w_old]
    lib = _library_for(*tensors)
    if lib is None:
        return None
    p, n = points_per_triangle, derivs.shape[1]
    e = n // (2 * p)
    f = phi[:3].reshape(3, 2, e, p, 12)[:, :, 0].permute(1, 2, 0, 3).contiguous()  # (2, P, 3, 12)
    tensors = [t.contiguous() for t in tensors[1:]]
    out = derivs.new_empty(2 * e, 36, 36)
    code = lib.reparametrize_element_matrices(2 * e, e, p, f.data_ptr(), *(t.data_ptr() for t in tensors),
                                              float(w_shape), out.data_ptr())
    if code != 0:
        raise MemoryError("the re-parametrization kernel could not allocate its workspace")
    return out


def surface_fields(derivs: torch.Tensor):
    """The pointwise surface fields of D (k, N, 3), k = 3 or 6, by the kernel, or None where it does not apply.

    Returns (normals (N, 3), metric (N, 2, 2), area element (N,)) and for k = 6 also (second form (N, 2, 2),
    H, K, k1, k2 (N,)), the same as geometry.surface.geometry_from_derivatives computes in torch.
    """
    lib = _library_for(derivs)
    if lib is None:
        return None
    derivs = derivs.detach().contiguous()
    k, n = derivs.shape[0], derivs.shape[1]
    out = [derivs.new_empty(n, 3), derivs.new_empty(n, 2, 2), derivs.new_empty(n)]
    if k == 6:
        out += [derivs.new_empty(n, 2, 2)] + [derivs.new_empty(n) for _ in range(4)]
    pointers = [t.data_ptr() for t in out] + [None] * (9 - len(out))
    lib.surface_fields(n, k, derivs.data_ptr(), *pointers)
    return tuple(out)


def surface_fields_vjp(derivs: torch.Tensor, cotangents) -> torch.Tensor:
    """dL/dD (k, N, 3) from the cotangents of :func:`surface_fields`' outputs (in its order) by the kernel.

    A cotangent may be None (zero).  The position slot's row is zero (r passes to the geometry unchanged;
    its cotangent is added by the caller).
    """
    lib = library()
    derivs = derivs.detach().contiguous()
    k, n = derivs.shape[0], derivs.shape[1]
    cotangents = [None if g is None else g.contiguous() for g in cotangents]
    out = derivs.new_zeros(k, n, 3)
    pointers = [None if g is None else g.data_ptr() for g in cotangents] + [None] * (8 - len(cotangents))
    lib.surface_fields_vjp(n, k, derivs.data_ptr(), *pointers, out.data_ptr())
    return out


def point_product(phi: torch.Tensor, index: torch.Tensor, y: torch.Tensor) -> torch.Tensor | None:
    """(k, M, 3) D[q, i] = sum_j phi[q, i, j] Y[index[i, j]] by the kernel, or None where it does not apply.

    Args:
        phi: (k, M, 12) basis quantities at M points; index: (M, 12) int64 rows of y, on the CPU and in
            range (the kernel does not check them); y: (C, 3).
    """
    lib = _library_for(phi, y)
    if lib is None:
        return None
    phi, index, y = phi.contiguous(), index.contiguous(), y.detach().contiguous()
    k, m = phi.shape[0], phi.shape[1]
    out = y.new_empty(k, m, 3)
    lib.point_product(m, k, phi.data_ptr(), index.data_ptr(), y.data_ptr(), out.data_ptr())
    return out


def point_product_vjp(phi: torch.Tensor, index: torch.Tensor, cotangent: torch.Tensor, num_rows: int) -> torch.Tensor:
    """(num_rows, 3) dL/dY from the cotangent (k, M, 3) of :func:`point_product`'s D, by the kernel."""
    lib = library()
    phi, index, cotangent = phi.contiguous(), index.contiguous(), cotangent.contiguous()
    k, m = phi.shape[0], phi.shape[1]
    out = cotangent.new_zeros(num_rows, 3)
    lib.point_product_vjp(m, k, phi.data_ptr(), index.data_ptr(), cotangent.data_ptr(), out.data_ptr())
    return out


__all__ = ["applies", "cache_dir", "enabled", "library", "point_product", "point_product_vjp",
           "reparametrize_element_matrices", "reparametrize_objective", "status", "structured_element_matrices",
           "surface_blocks", "surface_fields", "surface_fields_vjp"]
