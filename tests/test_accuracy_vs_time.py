"""experiments/accuracy_vs_time.py --quick: the CSV, the orders it shows, the figure, the recommendation."""
import csv
import math

import pytest


@pytest.fixture(scope="module")
def study(load_script):
    return load_script("experiments/accuracy_vs_time.py")


@pytest.fixture(scope="module")
def quick_run(study, tmp_path_factory):
    out = tmp_path_factory.mktemp("accuracy_vs_time")
    study.main(["--quick", "--studies", "bending", "--out", str(out)])
    with open(out / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return out, rows


@pytest.fixture(scope="module")
def model_run(study, tmp_path_factory):
    """The quick model-problem study: two 9 x 13 runs against a tight 9 x 13 reference, up to t = 1 s."""
    out = tmp_path_factory.mktemp("accuracy_model_problem")
    rows = study.main(["--quick", "--studies", "model_problem", "--out", str(out)])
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
    assert "![error against time, bending](accuracy_vs_time.png)" in text
    assert "## Cotangent baseline: vertex areas and free edges" in text
    assert prefix.with_suffix(".png").stat().st_size > 10_000


# ---------------------------------------------------------------------- the model problem
@pytest.mark.slow  # three runs of the section-4 scene to t = 1 s: about 80 s
def test_model_problem_rows_measure_each_case_against_the_reference(study, model_run):
    out, rows = model_run
    mp = study.model_problem_accuracy
    assert {r["case"] for r in rows} == {"tip displacement at 1 s", "final shape",
                                         "final shape, median distance"}  # no rupture before 1 s
    assert {(r["setting"], r["dtype"]) for r in rows} == {(s.name, s.dtype) for s in mp.QUICK_SWEEP}
    for r in rows:
        assert r["study"] == mp.STUDY and r["n"] == 9 and r["unconverged"] == 0
        assert r["seconds"] > 0 and math.isfinite(r["error"])
    tip = {r["dtype"]: r for r in rows if r["case"] == "tip displacement at 1 s"}
    # the tip follows the obstacle's 100 nm: the tip of every run and of the reference is near 100 nm
    for r in tip.values():
        assert 95.0 < r["value"] < 100.5 and 95.0 < r["exact"] < 100.5
        assert r["error"] == pytest.approx(abs(r["value"] - r["exact"]) / r["exact"], rel=1e-9)
    shape = {r["dtype"]: r["error"] for r in rows if r["case"] == "final shape"}
    # same grid as the reference, so only the tolerance and dtype differ.  The bulge's flanks are soft
    # (about 0.2 pN/nm: 20 pN over 100 nm), so tolerances of 0.0025 pN (float64) and 0.25 pN (float32)
    # against the reference's 0.00025 pN leave nm-scale differences, larger for the looser one
    assert 0.0 < shape["float64"] < shape["float32"] < 0.1
    figure = out / "pareto_model_problem.png"
    assert figure.stat().st_size > 10_000


@pytest.mark.slow  # three runs of the section-4 scene to t = 1 s: about 80 s
def test_model_problem_runs_are_reused(study, model_run):
    """A second sweep reads the finished run folders (nothing lost, nothing re-run)."""
    out, rows = model_run
    summaries = sorted((out / "model_problem").glob("*/summary.json"))
    assert len(summaries) == 3
    stamps = [p.stat().st_mtime_ns for p in summaries]
    again = study.main(["--quick", "--studies", "model_problem", "--out", str(out)])
    assert [p.stat().st_mtime_ns for p in summaries] == stamps
    assert [(r["case"], r["setting"], r["error"], r["seconds"]) for r in again] == \
        [(r["case"], r["setting"], r["error"], r["seconds"]) for r in rows]
    # the CSV of this folder holds the one study run into it (another study's rows would be kept beside)
    assert {r["study"] for r in study.read_csv(out / "results.csv")} == {"model problem"}


def test_model_problem_errors_by_hand(study):
    """Each case's error on hand-made results: a flat sheet and the same sheet 3 nm higher."""
    import torch

    from torchmembrane.membrane import Membrane

    mp = study.model_problem_accuracy
    flat = Membrane(9, 9, 400.0, 400.0, q=1)
    lifted = Membrane(9, 9, 400.0, 400.0, q=1)
    with torch.no_grad():
        lifted.control_points[..., 2] += 3.0
    reference = dict(tip=100.0, rupture=2.5, final=flat)
    assert mp.errors(reference, reference) == {"tip displacement at 1 s": 0.0, "rupture time": 0.0,
                                               "final shape": 0.0, "final shape, median distance": 0.0}
    result = dict(tip=99.0, rupture=2.55, final=lifted)
    got = mp.errors(result, reference)
    assert got["tip displacement at 1 s"] == pytest.approx(0.01, rel=1e-12)
    assert got["rupture time"] == pytest.approx(0.02, rel=1e-12)
    assert got["final shape"] == pytest.approx(3.0 / mp.TRAVEL, rel=1e-9)  # Hausdorff 3 nm over 100 nm
    assert got["final shape, median distance"] == pytest.approx(3.0 / mp.TRAVEL, rel=1e-9)  # every sample 3 nm off
    assert mp.errors(dict(result, rupture=None), reference)["rupture time"] == math.inf
    assert "rupture time" not in mp.errors(result, dict(reference, rupture=None))  # no reference rupture: no case
