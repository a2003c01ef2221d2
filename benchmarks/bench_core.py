"""Forward and backward of the core membrane against a plain scipy.sparse product, side by side.

    python benchmarks/bench_core.py [--n 129] [--q 4] [--repeat 5] [--threads 2]

Measures in one run, on the same control points:
  * the six basis products (value and five derivatives) with scipy.sparse (stacked CSR),
    with the torch sparse backend and with the element (gather + dense) backend;
  * the full forward (products + geometry) and forward + backward of Bending + AreaGlobal;
  * the memory of the basis each backend keeps.
Prints a markdown table of median times and ratios.
"""
from __future__ import annotations

import argparse
import datetime
import os
import statistics
import time


def _threads(n: int) -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)


def timed(fn, repeat):
    fn()  # warm up
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=129)
    parser.add_argument("--q", type=int, default=4)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    _threads(args.threads)
    import numpy as np
    import torch

    import torchmembrane as tm
    from torchmembrane.runtime import keep_freed_memory

    torch.set_num_threads(args.threads)
    keep_freed_memory()  # as the entry points ship (torchmembrane.runtime); TORCHMEMBRANE_MALLOC=system: glibc's
    sheet = tm.surfaces.SinusoidalSheet()
    fitted = tm.Membrane.fit(sheet.fn, args.n, args.n, sheet.L1, sheet.L2, q=args.q)
    sparse_mem = tm.Membrane(args.n, args.n, sheet.L1, sheet.L2, q=args.q, control_points=fitted.control_points, backend="sparse")
    matrix = fitted.sparse_matrix()
    y_np = fitted.periodic_part().detach().numpy().copy()
    g_np = np.random.default_rng(0).standard_normal((matrix.shape[0], 3))
    matrix_t = matrix.T.tocsr()
    energy = tm.energies.EnergySum(bending=tm.energies.Bending(82.0), area=tm.energies.AreaGlobal(1e-3, sheet.area))

    def fwd_bwd(mem):
        def run():
            mem.zero_grad(set_to_none=True)
            total, _ = energy(mem())
            total.backward()

        return run

    rows = {}
    rows["scipy: six products B @ Y"] = timed(lambda: matrix @ y_np, args.repeat)
    rows["scipy: transpose products B^T @ G"] = timed(lambda: matrix_t @ g_np, args.repeat)
    with torch.no_grad():
        rows["torch sparse: six products"] = timed(lambda: sparse_mem.derivatives(), args.repeat)
        rows["element: six products"] = timed(lambda: fitted.derivatives(), args.repeat)
        rows["element: forward (products + geometry)"] = timed(lambda: fitted(), args.repeat)
        rows["torch sparse: forward"] = timed(lambda: sparse_mem(), args.repeat)
    rows["element: forward + backward of bending + area"] = timed(fwd_bwd(fitted), args.repeat)
    rows["torch sparse: forward + backward of bending + area"] = timed(fwd_bwd(sparse_mem), args.repeat)

    base = rows["scipy: six products B @ Y"]
    elem_fwd = rows["element: forward (products + geometry)"]
    mem_element = sum(b.numel() * b.element_size() for b in fitted.basis.buffers())
    sparse_bytes = matrix.data.nbytes + matrix.indices.nbytes + matrix.indptr.nbytes
    print(f"# Core benchmark ({datetime.date.today()}, {os.cpu_count()} cores, {args.threads} threads, "
          f"n1 = n2 = {args.n}, q = {args.q}, {fitted.num_points} points, {fitted.grid.num_control} control points)\n")
    print("| measurement | median time (s) | / scipy six products |")
    print("|---|---|---|")
    for name, t in rows.items():
        print(f"| {name} | {t:.4f} | {t / base:.2f} |")
    print()
    print(f"* element six products / scipy six products: {rows['element: six products'] / base:.2f} (goal <= 1.5)")
    bwd = rows["element: forward + backward of bending + area"] - elem_fwd
    print(f"* element backward alone / element forward: {bwd / elem_fwd:.2f} (goal <= 2)")
    print(f"* basis memory: element backend {mem_element / 2**20:.1f} MiB (all buffers); "
          f"stacked sparse matrix {sparse_bytes / 2**20:.1f} MiB (x2 with its stored transpose)")


if __name__ == "__main__":
    main()
