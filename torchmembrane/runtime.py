"""Process-wide settings for a long run: glibc's malloc keeps the memory it frees.

PyTorch's CPU tensors come from the C library's malloc.  glibc maps a block larger than
its mmap threshold (128 KiB at first, raised as far as 32 MiB as such blocks are freed)
fresh from the kernel and unmaps it when it is freed, and it gives the heap's free top
back once that is larger than its trim threshold.  The next tensor of that size then
touches new pages, and the kernel zeroes each 4 KiB page at its first touch (a minor page
fault).  An energy-and-gradient evaluation allocates and frees every one of its
temporaries, so it pays that again and again:

* n = 129, q = 4 (524k points, Bending + AreaGlobal): 56-107 thousand faults an
  evaluation, 0.38-0.61 s; with the settings below 0-2 thousand, 0.23-0.25 s
  (benchmarks/README.md, "A ninth pass");
* the section 4 scene (5376 points; the Hessian's (N, 18, 18) blocks are 14 MB): 12
  thousand faults a step, 0.9 thousand with them, and no change in its time beyond noise.

:func:`keep_freed_memory` sets M_MMAP_MAX = 0 (every block from the heap) and
M_TRIM_THRESHOLD = 2^31 - 1 bytes (the heap's free top is given back only beyond 2 GiB), so
a block freed by one evaluation is reused by the next.  The process then holds the
largest heap it has needed (its peak resident memory, a few per cent more at n = 129),
which a simulation needs again at the next step anyway.  Nothing computed changes: the same
arithmetic runs on other addresses (tested bitwise, tests/test_runtime.py).

It is a process-wide change, so the library never makes it on its own: the command line,
the sweep workers, the experiments and the benchmarks call it at their start, and a
notebook may.  ``TORCHMEMBRANE_MALLOC=system`` in the environment leaves glibc's defaults
(benchmarks/README.md compares the two).  Elsewhere (macOS, Windows, musl) it does nothing.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

ENV = "TORCHMEMBRANE_MALLOC"  # "system": keep_freed_memory() changes nothing

# mallopt's parameters (glibc malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
TRIM_THRESHOLD = 2**31 - 1  # the largest value mallopt takes (an int): 2 GiB of free top kept


def _glibc():
    """The C library as a ctypes handle when it is glibc, else None."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") else None


def malloc_setting() -> str:
    """``TORCHMEMBRANE_MALLOC`` as "kept" (also when unset) or "system"; any other value is an error that names it."""
    setting = os.environ.get(ENV, "").strip().lower()
    if setting not in ("", "kept", "system"):
        raise ValueError(f"{ENV} must be 'kept' or 'system' (or unset), got {os.environ[ENV]!r}")
    return setting or "kept"


def keep_freed_memory() -> bool:
    """Make glibc's malloc keep freed memory for reuse (see the module docstring); whether it did.

    False where the C library is not glibc, or ``TORCHMEMBRANE_MALLOC=system`` is set.  Calling it
    again changes nothing more.
    """
    if malloc_setting() == "system":
        return False
    libc = _glibc()
    if libc is None:
        return False
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    return bool(libc.mallopt(M_MMAP_MAX, 0)) and bool(libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
