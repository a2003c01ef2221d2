"""A scene simulates only the effects it names: an effect switched off is neither built nor evaluated."""
from __future__ import annotations

import collections
import copy
import tomllib
import warnings
from pathlib import Path

import pytest
import torch

from torchmembrane import energies
from torchmembrane.energies.regularization import MeshRegularity, TangentialFriction
from torchmembrane.simulation.build import build
from torchmembrane.simulation.scene import Scene

ROOT = Path(__file__).resolve().parents[1]

#: effect -> (energy class, term name, inputs that only this effect of the minimal scene needs)
EFFECTS = {
    "bending": (energies.Bending, "bending", set()),
    "area": (energies.AreaGlobal, "area", set()),
    "push": (energies.Push, "push", {"distances"}),
    "volume": (energies.Volume, "volume", {"frozen_geometry"}),
    "edges": (energies.EdgeHold, "edges", {"boundary"}),
    "tangential": (TangentialFriction, "friction", set()),
    "mesh": (MeshRegularity, "mesh", set()),
}


def minimal_dict(without: str | None = None) -> dict:
    """The shipped minimal scene on a 9 x 9 grid, q = 2, optionally with one effect switched off."""
    data = tomllib.loads((ROOT / "experiments" / "scenes" / "minimal.toml").read_text())
    data = copy.deepcopy(data)
    data["membrane"].update(n1=9, n2=9, q=2)
    data["time"]["t_end"] = 0.3
    if without is not None:
        del data["effects"][without]
    return data


@pytest.fixture
def calls(monkeypatch):
    """Counts of constructions and evaluations of every energy class of the minimal scene."""
    counter = collections.Counter()
    for cls, name, _ in EFFECTS.values():
        init, forward = cls.__init__, cls.forward

        def counted_init(self, *args, _init=init, _name=name, **kwargs):
            counter[f"init:{_name}"] += 1
            _init(self, *args, **kwargs)

        def counted_forward(self, *args, _forward=forward, _name=name, **kwargs):
            counter[f"forward:{_name}"] += 1
            return _forward(self, *args, **kwargs)

        monkeypatch.setattr(cls, "__init__", counted_init)
        monkeypatch.setattr(cls, "forward", counted_forward)
    return counter


def exercise(problem, evaluations: int = 3):
    """What a solve does: reference, freeze, closures, the preconditioner. Returns the last (total, parts)."""
    problem.start_solve()
    problem.freeze()
    for _ in range(evaluations):
        total, parts = problem.closure()
    problem.preconditioner()
    problem.freeze()
    return total, parts


def assert_sum_of_parts(problem, total, parts):
    assert set(parts) == set(problem.energy.terms)
    assert torch.allclose(total, torch.stack(list(parts.values())).sum(), rtol=1e-13, atol=0.0)
    with torch.no_grad():
        inputs = problem.inputs(problem.membrane())
        for name, term in problem.energy.terms.items():  # each part is its term alone
            assert torch.allclose(parts[name], term(inputs), rtol=1e-12, atol=1e-12), name


def test_full_minimal_scene_builds_every_term_and_sums_them(calls):
    run = build(Scene.from_dict(minimal_dict()))
    problem = run.problem
    assert list(problem.energy.terms) == ["bending", "area", "push", "volume", "edges", "friction", "mesh"]
    assert problem.requires == {"distances", "frozen_geometry", "boundary"}
    total, parts = exercise(problem)
    assert problem.counts["search"] >= 2 and problem.counts["boundary"] >= 3
    for _, name, _ in EFFECTS.values():
        assert calls[f"init:{name}"] == 1 and calls[f"forward:{name}"] >= 3, name
    assert_sum_of_parts(problem, total, parts)


@pytest.mark.parametrize("effect", list(EFFECTS))
def test_effect_switched_off_is_not_built_or_evaluated(calls, effect):
    cls, name, only_inputs = EFFECTS[effect]
    scene = Scene.from_dict(minimal_dict(without=effect))
    assert effect not in scene.effects.active
    with warnings.catch_warnings():  # without push, the obstacle is warned about as unused
        warnings.simplefilter("ignore" if effect == "push" else "error")
        run = build(scene)
    problem = run.problem
    assert name not in problem.energy.terms
    assert not any(isinstance(t, cls) for t in problem.energy.terms.values())
    assert not (problem.requires & only_inputs), problem.requires
    total, parts = exercise(problem)
    assert calls[f"init:{name}"] == 0 and calls[f"forward:{name}"] == 0
    for _, other, _ in EFFECTS.values():  # everything else is still there and evaluated
        if other != name:
            assert calls[f"forward:{other}"] >= 3, other
    if effect == "push":
        assert "search" not in problem.counts
        assert problem.contact is None
    else:
        assert problem.counts["search"] >= 2
    if effect == "edges":
        assert "boundary" not in problem.counts
    else:
        assert problem.counts["boundary"] >= 3
    if effect == "volume":
        assert problem.frozen_geometry is None and not problem.needs_frozen_shape
    assert "frozen_boundary" not in problem.requires  # no pull in the minimal scene
    assert_sum_of_parts(problem, total, parts)


def test_parts_do_not_depend_on_the_other_terms():
    """At the initial shape each named part is the same whether or not another effect is on."""
    def parts_of(data):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the scene without push keeps its (unused) obstacle
            problem = build(Scene.from_dict(data)).problem
        problem.start_solve()
        problem.freeze()
        with torch.no_grad():
            return problem()[1]

    full = parts_of(minimal_dict())
    for effect in ("area", "push"):
        reduced = parts_of(minimal_dict(without=effect))
        assert set(reduced) == set(full) - {EFFECTS[effect][1]}
        for name, value in reduced.items():
            assert torch.equal(value, full[name]), (effect, name)


def test_no_second_derivatives_without_a_curvature_term():
    """Without Bending the problem asks the membrane for first-order geometry only."""
    from torchmembrane.simulation.build import build as _build
    from torchmembrane.simulation.scene import Scene as _Scene, load_scene as _load
    from pathlib import Path as _Path

    data = _load(_Path(__file__).resolve().parents[1] / "experiments" / "scenes" / "minimal.toml").to_dict()
    data["membrane"].update(n1=9, n2=9, q=2)
    with_bending = _build(_Scene.from_dict(data)).problem
    assert with_bending.second_order
    del data["effects"]["bending"]
    problem = _build(_Scene.from_dict(data)).problem
    assert not problem.second_order
    geo = problem.membrane(second_order=problem.second_order)
    assert geo.mean_curvature is None and geo.r11 is None and geo.second_form is None
    full = problem.membrane()
    import torch as _torch
    _torch.testing.assert_close(geo.points, full.points)
    _torch.testing.assert_close(geo.normals, full.normals)
    problem.start_solve()
    total, parts = problem()
    assert _torch.isfinite(total) and "bending" not in parts


def test_tension_switched_on_is_built_after_the_area_term():
    data = minimal_dict()
    data["effects"]["tension"] = {"sigma": 0.02}
    problem = build(Scene.from_dict(data)).problem
    assert list(problem.energy.terms) == ["bending", "area", "tension", "push", "volume", "edges", "friction", "mesh"]
    total, parts = exercise(problem)
    assert parts["tension"].item() == pytest.approx(0.02 * float(problem.membrane().area.detach()), rel=1e-12)
    assert_sum_of_parts(problem, total, parts)


def test_rear_switched_on_is_built_before_the_edges_and_the_edges_hold_the_initial_boundary():
    data = minimal_dict()
    data["effects"]["rear"] = {"mu_rear": 100.0, "direction": [0.0, 0.0, 1.0]}
    problem = build(Scene.from_dict(data)).problem
    assert list(problem.energy.terms) == ["bending", "area", "push", "volume", "rear", "edges", "friction", "mesh"]
    with torch.no_grad():
        start = problem.membrane.boundary().points
    torch.testing.assert_close(problem.energy.terms["edges"].ref_points, start, rtol=0.0, atol=0.0)
    total, parts = exercise(problem)
    assert parts["edges"].item() == 0.0  # nothing has moved yet
    assert_sum_of_parts(problem, total, parts)
