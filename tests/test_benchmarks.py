"""benchmarks/run_all.py --quick: every benchmark runs and its table lands in the README."""
import os

import pytest


@pytest.mark.slow  # about two minutes on two cores: CI runs it in the slow step
def test_run_all_quick_writes_every_table(tmp_path, load_script):
    run_all = load_script("benchmarks/run_all.py")
    out = tmp_path / "README.md"
    assert run_all.main(["--quick", "--threads", "1", "--out", str(out)]) == 0
    text = out.read_text()
    assert f"{os.cpu_count()} cores" in text
    for bench in run_all.BENCHMARKS:
        assert f"## {bench.name}" in text
    assert "per point (us)" in text and "fitted exponent p" in text  # the scaling table
    assert "| M | obstacles alone (s)" in text  # the distance table
    assert "failed" not in text and "timed out" not in text


def test_scaling_slope_is_the_log_log_slope(load_script):
    scaling = load_script("benchmarks/bench_scaling.py")
    assert abs(scaling._slope([1.0, 10.0, 100.0], [2.0, 20.0, 200.0]) - 1.0) < 1e-12
    assert abs(scaling._slope([1.0, 4.0], [1.0, 2.0]) - 0.5) < 1e-12
