"""experiments/accuracy_vs_time.py --quick: the CSV, the orders it shows, the figure, the recommendation."""
import csv
import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("accuracy_vs_time", ROOT / "experiments" / "accuracy_vs_time.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def quick_run(study, tmp_path_factory):
    out = tmp_path_factory.mktemp("accuracy_vs_time")
    study.main(["--quick", "--out", str(out)])
    with open(out / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return out, rows


def test_csv_has_the_columns_and_every_setting(study, quick_run):
    _, rows = quick_run
    assert list(rows[0])[: len(study.COLUMNS)] == list(study.COLUMNS)
    cases = {r["case"] for r in rows}
    assert cases == set(study.SURFACES)
    settings = {r["setting"] for r in rows}
    assert settings == set(study.SPLINE_RULES) | {study.COTANGENT}
    assert {r["dtype"] for r in rows} == {"float32", "float64"}
    # one row per (case, setting, dtype, n)
    assert len(rows) == len(cases) * len(settings) * 2 * len(study.QUICK_SIZES)
    for r in rows:
        assert float(r["seconds"]) > 0 and float(r["error"]) >= 0
        assert int(r["points"]) > 0 and int(r["dof"]) > 0


@pytest.mark.parametrize("setting", ["radon7 q=1", "gauss 4x4"])
@pytest.mark.parametrize("case", ["sinusoidal sheet", "hairpin"])
def test_errors_of_the_high_order_rule_decrease_with_n(quick_run, setting, case):
    _, rows = quick_run
    curve = sorted((r for r in rows if r["case"] == case and r["setting"] == setting and r["dtype"] == "float64"),
                   key=lambda r: int(r["n"]))
    errors = [float(r["error"]) for r in curve]
    assert [int(r["n"]) for r in curve] == [9, 17, 33]
    assert errors[0] > errors[1] > errors[2]
    assert errors[1] / errors[2] > 12  # fourth order: 16 per halving of h, from n = 17 on


def test_the_cotangent_baseline_is_second_order(quick_run):
    _, rows = quick_run
    curve = sorted((r for r in rows if r["case"] == "sinusoidal sheet" and r["method"] == "cotangent"
                    and r["dtype"] == "float64"), key=lambda r: int(r["n"]))
    errors = [float(r["error"]) for r in curve]
    assert 3.5 < errors[1] / errors[2] < 4.5


def test_the_figure_is_a_real_image(quick_run):
    import matplotlib.image

    out, _ = quick_run
    image = matplotlib.image.imread(out / "pareto.png")
    assert image.ndim == 3 and image.shape[2] in (3, 4)
    assert image.shape[0] > 300 and image.shape[1] > 800  # two panels side by side
    assert image[..., :3].std() > 0.05  # not a blank canvas


def test_the_recommendation_names_a_setting_per_target(study, quick_run):
    out, _ = quick_run
    text = (out / "recommendation.md").read_text()
    for case in study.SURFACES:
        assert f"bending: {case}" in text
    for target in ("1e-02", "1e-03", "1e-04"):
        for group in study.GROUPS:
            assert f"| {target} | {group} |" in text
    # the high-order rule reaches 1e-4 at n <= 33 on both surfaces
    assert text.count("| 1e-04 | spline, high-order rule | not reached") == 0


def test_reliable_ignores_a_lucky_coarse_point(study):
    curve = [dict(n=9, error=1e-5), dict(n=17, error=3e-3), dict(n=33, error=8e-4), dict(n=65, error=2e-4)]
    assert [r["n"] for r in study.reliable(curve, 1e-3)] == [33, 65]
    assert study.reliable(curve, 1e-6) == []


def test_render_only_redraws_from_the_csv_into_docs(study, quick_run, tmp_path):
    out, rows = quick_run
    prefix = tmp_path / "docs" / "accuracy_vs_time"
    again = study.main(["--render-only", "--out", str(out), "--docs", str(prefix)])
    assert len(again) == len(rows) and isinstance(again[0]["error"], float) and isinstance(again[0]["n"], int)
    text = prefix.with_suffix(".md").read_text()
    assert "![error against time](accuracy_vs_time.png)" in text
    assert "## Cotangent baseline: vertex areas and free edges" in text
    assert prefix.with_suffix(".png").stat().st_size > 10_000
