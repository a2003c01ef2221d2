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


def _part(run_all, name: str, body: str) -> str:
    return "\n".join([run_all.begin_marker(name), f"## {name}", body, run_all.end_marker(name)])


def test_splice_replaces_the_parts_run_and_keeps_the_notes_between(load_script):
    run_all = load_script("benchmarks/run_all.py")
    notes_a, notes_b = "A pass's notes, written by hand.", "Notes under b."
    existing = "\n".join(["# Benchmarks", "header", _part(run_all, "a", "old table a"), "", notes_a,
                          _part(run_all, "b", "old table b"), notes_b, ""])
    out = run_all.splice(existing, {"b": _part(run_all, "b", "new table b"), "c": _part(run_all, "c", "table c")})
    assert "new table b" in out and "old table b" not in out
    assert out.startswith("# Benchmarks\nheader\n" + _part(run_all, "a", "old table a") + "\n\n" + notes_a)
    assert out.index("new table b") < out.index(notes_b) < out.index("table c")  # c, missing, goes last
    assert out.count(run_all.begin_marker("b")) == 1 and out.count(run_all.end_marker("b")) == 1


@pytest.mark.parametrize("broken", ["begin only", "end first", "twice"])
def test_splice_names_the_benchmark_whose_markers_are_broken(load_script, broken):
    run_all = load_script("benchmarks/run_all.py")
    begin, end = run_all.begin_marker("scene"), run_all.end_marker("scene")
    existing = {"begin only": f"{begin}\ntable", "end first": f"{end}\ntable\n{begin}",
                "twice": f"{begin}\n{end}\n{begin}\n{end}"}[broken]
    with pytest.raises(ValueError, match="'scene'"):
        run_all.splice(existing, {"scene": _part(run_all, "scene", "new")})


def test_the_shipped_readme_has_one_part_per_benchmark(load_script):
    run_all = load_script("benchmarks/run_all.py")
    text = (run_all.HERE / "README.md").read_text()
    for bench in run_all.BENCHMARKS:
        begin, end = run_all.begin_marker(bench.name), run_all.end_marker(bench.name)
        assert text.count(begin) == 1 and text.count(end) == 1, bench.name
        assert text.index(begin) < text.index(f"## {bench.name}") < text.index(end)


def test_one_benchmark_rerun_leaves_the_rest_of_the_readme_byte_for_byte(tmp_path, load_script):
    run_all = load_script("benchmarks/run_all.py")
    shipped = (run_all.HERE / "README.md").read_text()
    out = tmp_path / "README.md"
    out.write_text(shipped)
    assert run_all.main(["--quick", "--only", "core", "--threads", "1", "--out", str(out)]) == 0
    text = out.read_text()
    begin, end = run_all.begin_marker("core"), run_all.end_marker("core")
    assert text[:text.index(begin)] == shipped[:shipped.index(begin)]
    assert text[text.index(end):] == shipped[shipped.index(end):]
    new = text[text.index(begin):text.index(end)]
    assert "bench_core.py --n 9 --q 2 --repeat 1 --threads 1" in new and "commit " in new
    assert "q = 2" in new and "524288 points" not in new  # the toy table in place of the shipped one


def test_a_quick_run_refuses_the_shipped_readme(load_script):
    run_all = load_script("benchmarks/run_all.py")
    with pytest.raises(SystemExit) as raised:
        run_all.main(["--quick", "--only", "core"])
    assert raised.value.code == 2


def test_a_failed_benchmark_keeps_its_earlier_table_and_fails_the_run(tmp_path, load_script, monkeypatch, capsys):
    run_all = load_script("benchmarks/run_all.py")
    shipped = (run_all.HERE / "README.md").read_text()
    out = tmp_path / "README.md"
    out.write_text(shipped)
    monkeypatch.setattr(run_all, "run_one", lambda bench, *a: ("python benchmarks/x.py", "failed (exit 1)", False, 1.0))
    assert run_all.main(["--quick", "--only", "scene", "--out", str(out)]) == 1
    assert out.read_text() == shipped
    assert "kept the README's earlier table of 'scene'" in capsys.readouterr().err
    fresh = tmp_path / "new.md"  # no earlier table: the error takes its place
    assert run_all.main(["--quick", "--only", "scene", "--out", str(fresh)]) == 1
    assert "failed (exit 1)" in fresh.read_text()
