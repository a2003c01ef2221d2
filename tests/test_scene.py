"""Scenes: the shipped files, the dict round trip, and one test per class of bad input.

Bad-input tests write a real TOML file and check that the message names the file, the
line of the offending key and its dotted field path.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

import pydantic

from torchmembrane.effects.bending import BendingConfig
from torchmembrane.simulation.build import build
from torchmembrane.simulation.scene import (
    Motion,
    ObstacleConfig,
    Scene,
    SceneError,
    TimeConfig,
    load_scene,
)

SCENES = Path(__file__).resolve().parent.parent / "experiments" / "scenes"

BASE = """\
name = "probe"
seed = 3

[membrane]
n1 = 9
n2 = 9
x_max = 400.0

[membrane.initial]
shape = "flat"
L2 = 400.0

[effects.bending]
mu_bend = 82.0

[effects.tether]
mu_tether = 1.0
f_max = 10.0

[effects.rear]
mu_rear = 100.0
direction = [0.0, 1.0, 0.0]

[[obstacles]]
position = [200.0, 200.0, -5.0]

[[obstacles]]
position = [100.0, 200.0, -5.0]
tethered = false

[[obstacles]]
position = [300.0, 200.0, -5.0]
motion = { kind = "piecewise_velocity", times = [0.0, 1.0], velocities = [[0.0, 0.0, 20.0], [0.0, 0.0, -20.0]] }

[time]
dt = 0.1
t_end = 2.0
"""


def _line(text: str, snippet: str, occurrence: int = 0) -> int:
    """1-based line of the ``occurrence``-th line containing ``snippet``."""
    hits = [i for i, line in enumerate(text.splitlines(), 1) if snippet in line]
    return hits[occurrence]


def _load_bad(tmp_path, text: str) -> SceneError:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SceneError) as info:
        load_scene(path)
    return info.value


def _expect(err: SceneError, tmp_path, field: str, line: int, reason: str) -> None:
    assert err.path == field
    assert err.line == line
    assert err.file == str(tmp_path / "bad.toml")
    where = f"{tmp_path / 'bad.toml'}:{line}: " if line is not None else f"{tmp_path / 'bad.toml'}: "
    assert str(err).startswith(f"{where}{field}: ")
    assert reason in err.reason, err.reason


def _replace(old: str, new: str, occurrence: int = 0) -> str:
    parts = BASE.split(old)
    assert len(parts) > occurrence + 1, f"{old!r} is not in BASE"
    return old.join(parts[: occurrence + 1]) + new + old.join(parts[occurrence + 1:])


# ---------------------------------------------------------------------- good input
def test_base_loads_with_defaults(tmp_path):
    path = tmp_path / "ok.toml"
    path.write_text(BASE)
    scene = load_scene(path)
    assert scene.effects.active == ("bending", "tether", "rear")
    assert scene.effects.area is None and scene.effects.push is None
    assert [o.tethered for o in scene.obstacles] == [True, False, True]
    assert scene.obstacles[0].motion == Motion()
    assert scene.membrane.q == 4 and scene.membrane.rule == "paper" and scene.membrane.L2 == 400.0
    assert scene.solver.max_iter == 200 and scene.solver.fixed_point_tol == 1e-3
    assert scene.output.checkpoint_every == 5 and scene.output.tensorboard is True
    assert scene.time == TimeConfig(t_end=2.0, dt=0.1, refine_events=True)
    assert scene.dtype == "float64" and scene.torch_dtype is torch.float64
    assert scene.filaments is None
    scene.check_supported()


def test_shipped_scenes_load():
    minimal = load_scene(SCENES / "minimal.toml")
    assert minimal.effects.active == ("bending", "area", "push", "volume", "edges", "tangential", "mesh")
    assert (minimal.membrane.n1, minimal.membrane.n2, minimal.membrane.q) == (17, 17, 4)
    assert minimal.membrane.L2 == 400.0 and minimal.time.t_end == 1.0
    (obstacle,) = minimal.obstacles
    assert obstacle.tethered is False
    assert obstacle.position_at(1.0) == pytest.approx((200.0, 200.0, 15.0))

    model = load_scene(SCENES / "tethered_obstacles.toml")
    assert model.effects.active == ("bending", "area", "area_local", "push", "tether", "pull", "rear")
    assert model.solver.coordinates == "normal" and model.solver.reparametrize is True
    assert [o.f_max for o in model.obstacles] == [None, 8.0, 8.0, 8.0, 8.0]  # the pins hold more
    assert model.membrane.initial.shape == "hairpin" and model.membrane.L2 == 600.0
    assert (model.membrane.n1, model.membrane.n2) == (17, 25)
    assert len(model.obstacles) == 5 and all(o.tethered for o in model.obstacles)
    assert model.obstacles[0].position_at(1.0) == pytest.approx((200.0, 100.0, 0.0))
    assert model.obstacles[0].position_at(2.0) == pytest.approx((200.0, 0.0, 0.0))
    assert model.motion_breakpoints() == (0.0, 1.0)
    for scene in (minimal, model):
        scene.check_supported()
        assert Scene.from_dict(json.loads(json.dumps(scene.to_dict()))) == scene


def test_dict_round_trip():
    data = {
        "name": "full", "seed": 7, "dtype": "float32",
        "membrane": {"n1": 5, "n2": 4, "x_max": 100.0, "q": 2, "rule": "gauss", "order": 3,
                     "initial": {"shape": "hairpin", "flat": 20.0, "turn": 50.0, "tip_y": 12.5}},
        "effects": {
            "bending": {"mu_bend": 82.0}, "area": {"mu_area": 1e-3}, "tension": {"sigma": 0.02},
            "area_local": {"mu_area_local": 1e-3, "alpha": 0.5, "beta": 2.0}, "push": {"mu_push": 1e3, "predictor": "elastic"},
            "tether": {"mu_tether": 1.0, "f_max": 10.0, "predictor": False}, "pull": {"mu_pull": 0.01}, "volume": {"mu_vol": 1e-4},
            "rear": {"mu_rear": 100.0, "direction": [0.0, 0.6, 0.8]}, "edges": {"mu_edge": 100.0},
            "tangential": {"mu_tan": 1e-2},
            "leading_edge": {"width": 20.0, "kappa_bar": 0.01, "mu_inex": 0.5, "mu_le_bend": 1e5,
                             "mu_curv": 1e3, "mu_sym": 1.0},
        },
        "obstacles": [
            {"position": [1.0, 2.0, 3.0], "tethered": False, "motion": {"kind": "fixed"}},
            {"position": [4.0, 5.0, 6.0], "tethered": True, "f_max": 3.0,
             "motion": {"kind": "piecewise_velocity", "times": [0.0, 0.5], "velocities": [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]]}},
        ],
        "time": {"t_end": 1.0, "dt": 0.05, "refine_events": False},
        "solver": {"method": "newton", "max_iter": 50, "grad_tol": 1e-5, "history": 5, "max_outer": 3,
                   "fixed_point_tol": 1e-2, "fixed_point_test": "gradient", "stop_on_cycle": False, "coordinates": "normal",
                   "translate": [0.0, 1.0, 0.0], "rotate": [1.0, 0.0, 0.0], "rotate_about": "front",
                   "predict_translation": False, "reparametrize": True,
                   "reparametrize_target": "area", "reparametrize_iter": 50, "reparametrize_every": 3,
                   "reparametrize_fidelity": 1e3},
        "output": {"checkpoint_every": 1, "mesh_every": 2, "tensorboard": False, "figures": False},
    }
    scene = Scene.from_dict(data)
    assert scene.to_dict() == data
    assert Scene.from_dict(json.loads(json.dumps(scene.to_dict()))) == scene
    assert scene.effects.leading_edge.width == 20.0


def test_defaults_are_filled_in_and_stable():
    scene = Scene.from_dict({"name": "m", "membrane": {"n1": 3, "n2": 2, "x_max": 10, "initial": {"shape": "flat", "L2": 5}}})
    out = scene.to_dict()
    assert out["membrane"] == {"n1": 3, "n2": 2, "x_max": 10.0, "q": 4, "rule": "paper", "order": 4,
                               "initial": {"shape": "flat", "L2": 5.0}}
    assert out["effects"] == {} and out["obstacles"] == [] and "time" not in out and "filaments" not in out
    assert out["solver"]["history"] == 10 and out["output"]["figures"] is True
    assert Scene.from_dict(out).to_dict() == out


def test_configs_are_frozen_and_validate_when_built_directly():
    scene = load_scene(SCENES / "minimal.toml")
    with pytest.raises(pydantic.ValidationError, match="frozen"):
        scene.name = "other"
    with pytest.raises(AttributeError, match="immutable"):
        scene.effects.bending = None
    # built directly, a config raises pydantic's own error, which names the field
    with pytest.raises(pydantic.ValidationError, match=r"mu_bend\n  Input should be greater than 0"):
        BendingConfig(mu_bend=0.0)
    with pytest.raises(pydantic.ValidationError, match=r"position\.1\n  Input should be a valid number"):
        ObstacleConfig(position=(0.0, "1", 0.0))
    # from a dict (as a scene file is read), the error is a SceneError in our words
    with pytest.raises(SceneError, match=r"^mu_bend: must be > 0, got 0$"):
        BendingConfig.from_dict({"mu_bend": 0.0})
    with pytest.raises(SceneError, match=r"^position\[1\]: must be a number, got str '1'$"):
        ObstacleConfig.from_dict({"position": [0.0, "1", 0.0]})


def test_motion_is_integrated_exactly():
    motion = Motion(kind="piecewise_velocity", times=(0.0, 1.0), velocities=((0.0, 100.0, 0.0), (0.0, -100.0, 0.0)))
    start = (200.0, 0.0, 0.0)
    assert motion.position_at(0.0, start) == (200.0, 0.0, 0.0)
    assert motion.position_at(0.5, start) == (200.0, 50.0, 0.0)
    assert motion.position_at(1.0, start) == (200.0, 100.0, 0.0)
    assert motion.position_at(2.5, start) == (200.0, -50.0, 0.0)
    assert motion.velocity_at(0.999) == (0.0, 100.0, 0.0) and motion.velocity_at(1.0) == (0.0, -100.0, 0.0)
    late = Motion(kind="piecewise_velocity", times=(0.5,), velocities=((2.0, 0.0, 0.0),))
    assert late.displacement(0.25) == (0.0, 0.0, 0.0) and late.velocity_at(0.25) == (0.0, 0.0, 0.0)
    assert late.displacement(1.5) == (2.0, 0.0, 0.0)
    assert Motion().position_at(10.0, start) == start


def test_hairpin_initial_shape_has_its_tip_at_tip_y_and_is_centred():
    scene = Scene.from_dict({"name": "h", "membrane": {"n1": 5, "n2": 5, "x_max": 400.0, "initial": {
        "shape": "hairpin", "flat": 150.0, "turn": 300.0, "tip_y": 25.0}}})
    fn = scene.membrane.initial.surface(scene.membrane.x_max)
    s2 = torch.linspace(0.0, scene.membrane.L2, 6001, dtype=torch.float64)
    r = fn(torch.full_like(s2, 123.0), s2)
    assert torch.all(r[:, 0] == 123.0)
    assert r[:, 1].max().item() == pytest.approx(25.0, abs=1e-9)
    assert (r[:, 2].max() + r[:, 2].min()).item() == pytest.approx(0.0, abs=1e-9)
    assert r[:, 2].max().item() > 50.0  # a real hairpin: the flats are apart


# ---------------------------------------------------------------------- bad input
def test_unknown_keys_are_named_with_their_line(tmp_path):
    text = _replace("seed = 3", "seed = 3\nsede = 4")
    _expect(_load_bad(tmp_path, text), tmp_path, "sede", _line(text, "sede"), "did you mean 'seed'")

    text = _replace("mu_tether = 1.0", "mu_tether = 1.0\nfmax = 3.0")
    _expect(_load_bad(tmp_path, text), tmp_path, "effects.tether.fmax", _line(text, "fmax"), "unknown key")

    text = _replace("[effects.bending]", "[effects.bendng]")
    _expect(_load_bad(tmp_path, text), tmp_path, "effects.bendng", _line(text, "bendng"), "did you mean 'bending'")

    text = _replace("tethered = false", "tethered = false\ncolor = \"red\"")
    _expect(_load_bad(tmp_path, text), tmp_path, "obstacles[1].color", _line(text, "color"), "unknown key")

    text = _replace('kind = "piecewise_velocity",', 'kind = "piecewise_velocity", speed = 1.0,')
    _expect(_load_bad(tmp_path, text), tmp_path, "obstacles[2].motion.speed", _line(text, "speed"), "unknown key")

    text = _replace('L2 = 400.0', 'L2 = 400.0\nturn = 3.0')
    _expect(_load_bad(tmp_path, text), tmp_path, "membrane.initial.turn", _line(text, "turn = 3.0"),
            "for shape = 'flat'")


def test_wrong_types_are_refused(tmp_path):
    text = _replace("mu_bend = 82.0", "mu_bend = true")
    _expect(_load_bad(tmp_path, text), tmp_path, "effects.bending.mu_bend", _line(text, "mu_bend"),
            "must be a number, got bool True")

    text = _replace("x_max = 400.0", 'x_max = "400"')
    _expect(_load_bad(tmp_path, text), tmp_path, "membrane.x_max", _line(text, "x_max"), "must be a number, got str")

    text = _replace("n1 = 9", "n1 = 9.0")
    _expect(_load_bad(tmp_path, text), tmp_path, "membrane.n1", _line(text, "n1 = "), "must be an integer, got float")

    text = _replace("tethered = false", "tethered = 0")
    _expect(_load_bad(tmp_path, text), tmp_path, "obstacles[1].tethered", _line(text, "tethered = 0"),
            "must be true or false")

    text = _replace('shape = "flat"', 'shape = "sphere"')
    _expect(_load_bad(tmp_path, text), tmp_path, "membrane.initial.shape", _line(text, "sphere"), "must be one of")

    text = _replace("[effects.bending]\nmu_bend = 82.0", "[effects]\nbending = 82.0")
    _expect(_load_bad(tmp_path, text), tmp_path, "effects.bending", _line(text, "bending = 82.0"),
            "must be a table, got float")

    text = _replace("n1 = 9", "n1 = 9\nrule = \"simpson\"")
    _expect(_load_bad(tmp_path, text), tmp_path, "membrane.rule", _line(text, "simpson"), "must be one of 'paper'")


def test_missing_required_keys_point_at_their_section(tmp_path):
    text = _replace('name = "probe"\n', "")
    _expect(_load_bad(tmp_path, text), tmp_path, "name", None, "is required but missing")

    text = _replace("n1 = 9\n", "")
    _expect(_load_bad(tmp_path, text), tmp_path, "membrane.n1", _line(text, "[membrane]"), "is required but missing")

    text = _replace("f_max = 10.0\n", "")
    _expect(_load_bad(tmp_path, text), tmp_path, "effects.tether.f_max", _line(text, "[effects.tether]"),
            "is required but missing")

    text = _replace("position = [100.0, 200.0, -5.0]\n", "")
    _expect(_load_bad(tmp_path, text), tmp_path, "obstacles[1].position", _line(text, "[[obstacles]]", 1),
            "is required but missing")

    text = _replace("L2 = 400.0\n", "")
    _expect(_load_bad(tmp_path, text), tmp_path, "membrane.initial.L2", _line(text, "[membrane.initial]"),
            "is required but missing")


@pytest.mark.parametrize("key, value, field", [
    ("mu_bend = 82.0", "mu_bend = 0.0", "effects.bending.mu_bend"),
    ("f_max = 10.0", "f_max = -1.0", "effects.tether.f_max"),
    ("mu_tether = 1.0", "mu_tether = 0", "effects.tether.mu_tether"),
    ("mu_rear = 100.0", "mu_rear = -100.0", "effects.rear.mu_rear"),
    ("x_max = 400.0", "x_max = 0.0", "membrane.x_max"),
    ("dt = 0.1", "dt = 0.0", "time.dt"),
])
def test_non_positive_moduli_are_refused(tmp_path, key, value, field):
    text = _replace(key, value)
    _expect(_load_bad(tmp_path, text), tmp_path, field, _line(text, value), "must be > 0")


@pytest.mark.parametrize("section, value", [
    ("[effects.area]\nmu_area = 0.0", "effects.area.mu_area"),
    ("[effects.push]\nmu_push = -2.0", "effects.push.mu_push"),
    ("[effects.pull]\nmu_pull = 0", "effects.pull.mu_pull"),
    ("[effects.tension]\nsigma = -0.02", "effects.tension.sigma"),
    ("[effects.edges]\nmu_edge = 0.0", "effects.edges.mu_edge"),
    ("[effects.volume]\nmu_vol = -1e-3", "effects.volume.mu_vol"),
    ("[effects.tangential]\nmu_tan = 0.0", "effects.tangential.mu_tan"),
    ("[effects.area_local]\nmu_area_local = 0.0\nalpha = 0.5\nbeta = 2.0", "effects.area_local.mu_area_local"),
    ("[effects.leading_edge]\nwidth = 0.0\nkappa_bar = 0.01", "effects.leading_edge.width"),
    ("[filaments]\ncount = 10\nf_stall = -0.1", "filaments.f_stall"),
])
def test_non_positive_moduli_of_the_other_sections_are_refused(tmp_path, section, value):
    text = _replace("[effects.rear]", section + "\n\n[effects.rear]")
    key = value.rsplit(".", 1)[1]
    _expect(_load_bad(tmp_path, text), tmp_path, value, _line(text, key + " ="), "must be > 0")


def test_local_area_bounds(tmp_path):
    section = "[effects.area_local]\nmu_area_local = 1e-3\nalpha = {}\nbeta = {}\n\n[effects.rear]"
    text = _replace("[effects.rear]", section.format(1.0, 2.0))
    _expect(_load_bad(tmp_path, text), tmp_path, "effects.area_local.alpha", _line(text, "alpha"), "must be < 1")
    text = _replace("[effects.rear]", section.format(0.5, 1.0))
    _expect(_load_bad(tmp_path, text), tmp_path, "effects.area_local.beta", _line(text, "beta"), "must be > 1")


@pytest.mark.parametrize("literal", ["nan", "inf", "-inf"])
def test_nan_and_inf_are_refused(tmp_path, literal):
    text = _replace("f_max = 10.0", f"f_max = {literal}")
    _expect(_load_bad(tmp_path, text), tmp_path, "effects.tether.f_max", _line(text, "f_max"), "must be finite")
    text = _replace("[300.0, 200.0, -5.0]", f"[300.0, {literal}, -5.0]")
    _expect(_load_bad(tmp_path, text), tmp_path, "obstacles[2].position[1]", _line(text, literal), "must be finite")


def test_vectors_of_the_wrong_length_are_refused(tmp_path):
    text = _replace("position = [300.0, 200.0, -5.0]", "position = [300.0, 200.0]")
    _expect(_load_bad(tmp_path, text), tmp_path, "obstacles[2].position", _line(text, "[300.0, 200.0]"),
            "must have 3 entries, got 2")

    text = _replace("[0.0, 0.0, -20.0]", "[0.0, -20.0]")
    _expect(_load_bad(tmp_path, text), tmp_path, "obstacles[2].motion.velocities[1]", _line(text, "velocities"),
            "must have 3 entries, got 2")

    text = _replace("times = [0.0, 1.0]", "times = [0.0, 1.0, 2.0]")
    _expect(_load_bad(tmp_path, text), tmp_path, "obstacles[2].motion.velocities", _line(text, "velocities"),
            "3 times but 2 velocities")

    text = _replace("direction = [0.0, 1.0, 0.0]", "direction = [0.0, 0.0, 0.0]")
    _expect(_load_bad(tmp_path, text), tmp_path, "effects.rear.direction", _line(text, "direction"), "non-zero")


@pytest.mark.parametrize("old, new, field, low", [
    ("n1 = 9", "n1 = 2", "membrane.n1", 3),
    ("n2 = 9", "n2 = 1", "membrane.n2", 2),
])
def test_too_small_resolution_is_refused(tmp_path, old, new, field, low):
    text = _replace(old, new)
    _expect(_load_bad(tmp_path, text), tmp_path, field, _line(text, new), f"must be >= {low}")


def test_times_must_ascend_and_dt_fit_in_t_end(tmp_path):
    text = _replace("times = [0.0, 1.0]", "times = [1.0, 1.0]")
    _expect(_load_bad(tmp_path, text), tmp_path, "obstacles[2].motion.times[1]", _line(text, "times"),
            "strictly ascending")

    text = _replace("times = [0.0, 1.0]", "times = [-1.0, 1.0]")
    _expect(_load_bad(tmp_path, text), tmp_path, "obstacles[2].motion.times[0]", _line(text, "times"), "must be >= 0")

    text = _replace("dt = 0.1", "dt = 2.5")
    _expect(_load_bad(tmp_path, text), tmp_path, "time.dt", _line(text, "dt = 2.5"), "must be <= t_end = 2 s")


def test_multiline_arrays_and_sub_tables_keep_line_numbers_right(tmp_path):
    motion = 'motion = { kind = "piecewise_velocity", times = [0.0, 1.0], velocities = [[0.0, 0.0, 20.0], [0.0, 0.0, -20.0]] }'
    table = (
        '[obstacles.motion]\nkind = "piecewise_velocity"\ntimes = [0.0, 1.0]\n'
        'velocities = [\n    [0.0, 0.0, 20.0],  # nm/s\n    [0.0, 0.0, -20.0],\n]\n'
    )
    text = _replace(motion, table)
    (tmp_path / "good.toml").write_text(text)
    assert load_scene(tmp_path / "good.toml").obstacles[2].motion.velocities[1] == (0.0, 0.0, -20.0)
    # the bracketed rows of the multi-line array are not mistaken for table headers
    bad = text.replace("t_end = 2.0", 't_end = 2.0\nrefine_events = "yes"')
    _expect(_load_bad(tmp_path, bad), tmp_path, "time.refine_events", _line(bad, "refine_events"),
            "must be true or false")
    bad = text.replace("    [0.0, 0.0, -20.0],\n]\n", "    [0.0, 0.0, -20.0],\n]\nwhen = 3\n")
    _expect(_load_bad(tmp_path, bad), tmp_path, "obstacles[2].motion.when", _line(bad, "when"), "unknown key")
    bad = text.replace("[0.0, 0.0, -20.0],", "[0.0, -20.0],")
    _expect(_load_bad(tmp_path, bad), tmp_path, "obstacles[2].motion.velocities[1]", _line(bad, "velocities"),
            "must have 3 entries")


def test_invalid_toml_names_file_and_line(tmp_path):
    text = _replace("n2 = 9", "n2 = = 9")
    err = _load_bad(tmp_path, text)
    assert err.path == "" and err.line == _line(text, "n2 = = 9")
    assert str(err).startswith(f"{tmp_path / 'bad.toml'}:{err.line}: invalid TOML")


def test_dict_errors_name_the_field_without_a_file():
    data = load_scene(SCENES / "minimal.toml").to_dict()
    data["obstacles"][0]["position"] = [1.0, 2.0, math.nan]
    with pytest.raises(SceneError) as info:
        Scene.from_dict(data)
    assert str(info.value) == "obstacles[0].position[2]: must be finite, got nan"
    assert info.value.file is None and info.value.line is None
    data["obstacles"] = {"position": [0.0, 0.0, 0.0]}
    with pytest.raises(SceneError, match=r"^obstacles: must be a list of tables"):
        Scene.from_dict(data)


@pytest.mark.parametrize("key, value, message", [
    ("reparametrize_target", "volume", "must be one of 'metric', 'area', got 'volume'"),
    ("reparametrize_iter", 0, "must be >= 1, got 0"),
    ("reparametrize_every", 0, "must be >= 1, got 0"),
    ("reparametrize_fidelity", -1.0, "must be > 0, got -1"),
])
def test_bad_reparametrize_settings_are_named(key, value, message):
    data = load_scene(SCENES / "minimal.toml").to_dict()
    data["solver"][key] = value
    with pytest.raises(SceneError) as info:
        Scene.from_dict(data)
    assert str(info.value) == f"solver.{key}: {message}"


def test_reparametrize_settings_reach_the_reparametrizer():
    data = load_scene(SCENES / "minimal.toml").to_dict()
    data["solver"].update(coordinates="normal", reparametrize=True, reparametrize_target="area",
                          reparametrize_iter=7, reparametrize_fidelity=250.0)
    rp = build(Scene.from_dict(data)).reparametrizer
    assert (rp.target, rp.max_iter, rp.fidelity) == ("area", 7, 250.0)


def test_reparametrize_every_k_steps_and_the_count_is_checkpointed():
    # with reparametrize_every = 2 the re-parametrization runs before steps 0, 2, 4, ...; its count is
    # process state, so a run restored from a checkpoint keeps the schedule
    from torchmembrane.simulation.loop import Simulation
    from torchmembrane.simulation.processes import Reparametrize

    data = load_scene(SCENES / "minimal.toml").to_dict()
    data["solver"].update(coordinates="normal", reparametrize=True, reparametrize_every=2, reparametrize_iter=2)
    data["time"].update(t_end=5 * data["time"]["dt"])
    run = build(Scene.from_dict(data))
    process = next(p for p in run.processes if isinstance(p, Reparametrize))
    rp, done = process.reparametrizer, []
    real_step = rp.step
    rp.step = lambda membrane: done.append(int(process.steps)) or real_step(membrane)
    sim = Simulation(run, t_end=data["time"]["t_end"])
    for _ in range(4):  # the relaxation (no processes), then three steps
        sim.step()
    assert done == [0, 2]
    saved = process.state()
    assert int(saved["steps"]) == 3
    process.steps.zero_()
    process.load_state(saved)
    sim.step()
    sim.step()
    assert done == [0, 2, 4]
