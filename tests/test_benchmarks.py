"""benchmarks/run_all.py --quick: every benchmark runs and its table lands in the README."""
import importlib.util
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    try:
        spec.loader.exec_module(module)
    finally:
        sys.modules.pop(spec.name, None)
    return module


def test_run_all_quick_writes_every_table(tmp_path):
    run_all = _load("run_all")
    out = tmp_path / "README.md"
    assert run_all.main(["--quick", "--threads", "1", "--out", str(out)]) == 0
    text = out.read_text()
    assert f"{os.cpu_count()} cores" in text
    for bench in run_all.BENCHMARKS:
        assert f"## {bench.name}" in text
    assert "per point (us)" in text and "fitted exponent p" in text  # the scaling table
    assert "| M | obstacles alone (s)" in text  # the distance table
    assert "failed" not in text and "timed out" not in text


def test_scaling_slope_is_the_log_log_slope():
    scaling = _load("bench_scaling")
    assert abs(scaling._slope([1.0, 10.0, 100.0], [2.0, 20.0, 200.0]) - 1.0) < 1e-12
    assert abs(scaling._slope([1.0, 4.0], [1.0, 2.0]) - 0.5) < 1e-12
