"""Derive the polynomial pieces of the three-direction quartic box spline.

The box spline of the paper (section 3.2), in lattice units u = s1/h1, v = s2/h2,

    M(u, v) = int_{-1}^{1} (1 - |tau|) (1 - |u - tau|)_+ (1 - |v - tau|)_+ dtau,

is integrated exactly with sympy on every triangle of the three-direction mesh
(lines u = i, v = j, u - v = k).  For a point (a, b) of the unit cell, the two
triangles are

    lower  (orientation 0):  0 <= b <= a <= 1,  vertices (0,0), (1,0), (1,1)
    upper  (orientation 1):  0 <= a <= b <= 1,  vertices (0,0), (1,1), (0,1)

and on each of them exactly 12 shifted box splines M(a - c1, b - c2) are
non-zero.  For every (orientation, centre c) the script writes the quartic
polynomial p(a, b) = M(a - c1, b - c2) as integer coefficients over a common
denominator into ``torchmembrane/geometry/_boxspline_table.py``.

Run:  python scripts/derive_boxspline.py            (rewrites the table)
      python scripts/derive_boxspline.py --check    (exit 1 if the table differs)
"""
from __future__ import annotations

import argparse
import itertools
import math
import pathlib
import sys

import sympy as sp

A, B, T = sp.symbols("a b tau", real=True)
MONOMIALS = [(p, d - p) for d in range(5) for p in range(d, -1, -1)]  # a^p b^r, degree <= 4
CENTROIDS = {0: (sp.Rational(2, 3), sp.Rational(1, 3)), 1: (sp.Rational(1, 3), sp.Rational(2, 3))}
TABLE = pathlib.Path(__file__).resolve().parents[1] / "torchmembrane" / "geometry" / "_boxspline_table.py"


def _hat_factor(x_expr, x_num, tau_num):
    """(1 - |x - tau|)_+ as a polynomial on an interval where the sign is fixed."""
    dist = x_num - tau_num
    if abs(dist) >= 1:
        return sp.Integer(0)
    return 1 - (x_expr - T) if dist > 0 else 1 + (x_expr - T)


def piece(orientation: int, c1: int, c2: int) -> sp.Expr:
    """Exact polynomial of M(a - c1, b - c2) on the triangle of the given orientation."""
    a0, b0 = CENTROIDS[orientation]
    u_expr, v_expr = A - c1, B - c2
    u0, v0 = a0 - c1, b0 - c2
    # breakpoints of the integrand in tau, as (numeric value at the centroid, symbolic expression)
    points = {(-1, sp.Integer(-1)), (0, sp.Integer(0)), (1, sp.Integer(1))}
    for off in (-1, 0, 1):
        points.add((u0 + off, u_expr + off))
        points.add((v0 + off, v_expr + off))
    inside = sorted((p for p in points if -1 <= p[0] <= 1), key=lambda p: p[0])
    total = sp.Integer(0)
    for (lo_num, lo), (hi_num, hi) in zip(inside[:-1], inside[1:]):
        if hi_num == lo_num:
            continue
        mid = (lo_num + hi_num) / 2
        weight = 1 - T if mid > 0 else 1 + T
        integrand = weight * _hat_factor(u_expr, u0, mid) * _hat_factor(v_expr, v0, mid)
        if integrand == 0:
            continue
        total += sp.integrate(sp.expand(integrand), (T, lo, hi))
    return sp.expand(total)


def derive():
    """Return {orientation: [(c1, c2, {monomial: Rational})]} for the 12 non-zero pieces."""
    table = {}
    for o in (0, 1):
        entries = []
        for c1, c2 in itertools.product(range(-2, 4), repeat=2):
            poly = piece(o, c1, c2)
            if poly == 0:
                continue
            coeffs = sp.Poly(poly, A, B).as_dict()
            entries.append((c1, c2, {m: sp.Rational(coeffs.get(m, 0)) for m in MONOMIALS}))
        if len(entries) != 12:
            raise RuntimeError(f"orientation {o}: expected 12 pieces, found {len(entries)}")
        total = sum(sum(c * A**p * B**r for (p, r), c in e[2].items()) for e in entries)
        if sp.expand(total) != 1:
            raise RuntimeError(f"orientation {o}: the pieces do not sum to one")
        table[o] = entries
    return table


def render(table) -> str:
    dens = [c.q for entries in table.values() for e in entries for c in e[2].values()]
    denom = math.lcm(*dens)
    lines = [
        '"""Polynomial pieces of the three-direction quartic box spline (generated).',
        "",
        "Written by scripts/derive_boxspline.py from the paper's convolution formula; do not edit.",
        "OFFSETS[o][k] is the centre (c1, c2) of the k-th box spline relative to the cell's",
        "lower-left corner; NUMERATORS[o][k][m] / DENOMINATOR is the coefficient of",
        "MONOMIALS[m] = (p, r), i.e. a**p * b**r, on the triangle of orientation o",
        '(0: 0 <= b <= a <= 1, 1: 0 <= a <= b <= 1)."""',
        "",
        f"DENOMINATOR = {denom}",
        f"MONOMIALS = {MONOMIALS!r}",
        "OFFSETS = (",
    ]
    for o in (0, 1):
        lines.append("    (" + ", ".join(f"({c1}, {c2})" for c1, c2, _ in table[o]) + "),")
    lines.append(")")
    lines.append("NUMERATORS = (")
    for o in (0, 1):
        lines.append("    (")
        for _, _, coeffs in table[o]:
            nums = [int(coeffs[m] * denom) for m in MONOMIALS]
            lines.append("        (" + ", ".join(str(n) for n in nums) + "),")
        lines.append("    ),")
    lines.append(")")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare with the stored table instead of writing it")
    args = parser.parse_args(argv)
    text = render(derive())
    if args.check:
        same = TABLE.exists() and TABLE.read_text() == text
        print("table is up to date" if same else "table differs from the derivation")
        return 0 if same else 1
    TABLE.write_text(text)
    print(f"wrote {TABLE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
