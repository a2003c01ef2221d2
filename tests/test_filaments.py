"""Actin filaments (paper section 5.2): buffers, rate laws and the stochastic step.

Statistical tests use a fixed seed and accept a count within 4 standard deviations of its
expectation (binomial sqrt(N p (1 - p)), or Poisson sqrt(N k dt) for event totals); with the
seed fixed they pass or fail deterministically, and a wrong law (k dt instead of
1 - exp(-k dt), a missing sub-step composition) lies 5 or more deviations away.
"""
from __future__ import annotations

import math
import re

import pytest
import torch

from torchmembrane.config import SceneError
from torchmembrane.filaments import (CAPPED, TETHERED, UNTETHERED, ActinConfig, Filaments, branch_directions,
                                     event_probability, mean_azimuth, orientation_angles,
                                     polymerization_rate, substeps_needed, tethered_density)

X_MAX, BAND = 1000.0, 300.0
SDS = 4.0  # the statistical tolerance, in standard deviations
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
Y = (0.0, 1.0, 0.0)


# ---------------------------------------------------------------------- helpers
def quiet(**changes) -> ActinConfig:
    """The defaults with every random event off unless ``changes`` switch it on."""
    return ActinConfig(**{"k_br_max": 0.0, "p_cap": 0.0, "k_tether": 0.0, **changes})


def make(n: int, status=UNTETHERED, direction=Y, *, x=None, dtype=torch.float64, device="cpu", **kwargs) -> Filaments:
    """n filaments at y = z = 0 spread over [0, X_MAX) in x (or at ``x``), all along ``direction``."""
    ends = torch.zeros(n, 3, dtype=dtype, device=device)
    ends[:, 0] = torch.arange(n, dtype=dtype, device=device) * (X_MAX / n) if x is None else x
    directions = torch.tensor(direction, dtype=dtype, device=device).expand(n, 3)
    return Filaments(ends, directions, status, **kwargs)


def network(n: int, seed: int = 0, dtype=torch.float64, device="cpu") -> Filaments:
    """n filaments of random status and direction near the plane membrane."""
    g = torch.Generator().manual_seed(seed)
    ends = torch.rand(n, 3, generator=g, dtype=torch.float64) * torch.tensor([X_MAX, 110.0, 120.0]) - \
        torch.tensor([0.0, 0.0, 60.0])
    directions = torch.randn(n, 3, generator=g, dtype=torch.float64)
    status = torch.randint(0, 3, (n,), generator=g)
    return Filaments(ends, directions, status, dtype=dtype, device=device)


def assert_binomial(count: int, n: int, p: float) -> None:
    sd = math.sqrt(n * p * (1 - p))
    assert abs(count - n * p) <= SDS * sd, f"{count} events, expected {n * p:.1f} +- {SDS} x {sd:.1f}"


def assert_poisson(count: int, mean: float) -> None:
    assert abs(count - mean) <= SDS * math.sqrt(mean), f"{count} events, expected {mean:.1f} +- {SDS} sd"


def angle_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(K,) angles in radians between rows (atan2 of |a x b| and a . b: accurate at any angle)."""
    return torch.atan2(torch.linalg.vector_norm(torch.linalg.cross(a, b), dim=-1), (a * b).sum(-1))


def chi_square_uniform(phi: torch.Tensor, bins: int = 12) -> float:
    counts = torch.histc(torch.remainder(phi, 2 * math.pi), bins=bins, min=0, max=2 * math.pi)
    expected = phi.numel() / bins
    return float(((counts - expected) ** 2 / expected).sum())


CHI2_11_999 = 31.26  # chi-square quantile 0.999 with 11 degrees of freedom (12 bins)


# ---------------------------------------------------------------------- the buffers
def test_buffers_follow_dtype_and_device_and_normalise():
    fil = Filaments([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]], [[0.0, 2.0, 0.0], [3.0, 0.0, 4.0]])
    assert fil.ends.dtype == torch.float64 and fil.status.dtype == torch.int8
    assert fil.ids.tolist() == [0, 1] and fil.parents.tolist() == [-1, -1] and fil.birth.tolist() == [0.0, 0.0]
    assert torch.allclose(fil.directions, torch.tensor([[0.0, 1.0, 0.0], [0.6, 0.0, 0.8]], dtype=torch.float64))
    assert fil.untethered.all() and len(fil) == 2 and "untethered=2" in repr(fil)
    small = fil.to(torch.float32)
    assert small.ends.dtype == small.directions.dtype == small.birth.dtype == torch.float32
    assert small.ids.dtype == torch.int64 and small.status.dtype == torch.int8


def test_masks_and_append():
    fil = make(3, torch.tensor([TETHERED, UNTETHERED, CAPPED]), ids=[4, 9, 2])
    assert fil.tethered.tolist() == [True, False, False] and fil.capped.tolist() == [False, False, True]
    assert fil.uncapped.tolist() == [True, True, False] and fil.untethered.tolist() == [False, True, False]
    fil.append(torch.ones(2, 3), torch.ones(2, 3), parents=[9, 9], birth=0.5)
    assert fil.ids.tolist() == [4, 9, 2, 10, 11] and fil.parents.tolist() == [-1, -1, -1, 9, 9]
    assert fil.birth.tolist() == [0, 0, 0, 0.5, 0.5] and fil.status.tolist() == [0, 1, 2, 1, 1]
    fil.append(torch.zeros(0, 3), torch.zeros(0, 3))
    assert len(fil) == 5
    with pytest.raises(ValueError, match="ids must be unique"):
        fil.append(torch.ones(1, 3), torch.ones(1, 3), ids=[4])


def test_state_round_trip_any_size():
    fil = network(7)
    fil.append(torch.ones(2, 3), torch.ones(2, 3), parents=[3, 5], birth=1.25)
    other = make(1)
    other.load_state(fil.state())
    for name, value in fil.state().items():
        assert torch.equal(getattr(other, name).cpu(), value) and getattr(other, name).dtype == value.dtype
    assert all(v.device.type == "cpu" for v in fil.state().values())


def test_wrap_is_periodic_into_zero_to_x_max():
    fil = make(6, x=torch.tensor([-1e-18, -0.5, X_MAX, X_MAX + 2.5, 2 * X_MAX - 1e-13, 3.0], dtype=torch.float64))
    fil.wrap(X_MAX)
    x = fil.ends[:, 0]
    assert bool(((x >= 0) & (x < X_MAX)).all())
    assert torch.allclose(x[1:4], torch.tensor([X_MAX - 0.5, 0.0, 2.5], dtype=torch.float64))
    assert x[5] == 3.0


# ---------------------------------------------------------------------- the rate laws
def test_polymerization_rate_law_and_its_limits():
    config = ActinConfig()
    assert config.gamma * config.f_stall * config.monomer_length / config.kT == pytest.approx(7.0)
    l = config.monomer_length
    force = torch.tensor([0.0, config.f_stall, 1e9, -1e9], dtype=torch.float64)
    k = polymerization_rate(force, torch.full_like(force, l), 120.0, config.gamma, config.f_stall, config.kT)
    assert k[0] / 120 == pytest.approx(1 / (1 + math.exp(-3.5)), rel=1e-12)  # 97 %
    assert k[1] / 120 == pytest.approx(1 / (1 + math.exp(3.5)), rel=1e-12)  # 3 %
    assert 0.97 < float(k[0]) / 120 < 0.971 and 0.029 < float(k[1]) / 120 < 0.03
    assert k[2] == 0 and k[3] == 120  # no overflow for any argument
    at_zero_delta = polymerization_rate(force, torch.zeros_like(force), 120.0, config.gamma, config.f_stall, config.kT)
    assert torch.equal(at_zero_delta, torch.full_like(force, 60.0))


def test_event_probability_and_substeps():
    assert float(event_probability(torch.tensor(1e-20, dtype=torch.float64), 1.0)) == pytest.approx(1e-20, rel=1e-12)
    assert float(event_probability(torch.tensor(2.0), 0.5)) == pytest.approx(1 - math.exp(-1), rel=1e-6)
    assert substeps_needed(10.0, 0.1, 0.1) == 10
    assert substeps_needed(10.0, 0.1001, 0.1) == 11
    assert substeps_needed(0.0, 0.1) == 1 and substeps_needed(0.5, 0.1) == 1
    with pytest.raises(ValueError, match="limit"):
        substeps_needed(1.0, 0.1, 0.0)


def density_loop(ends: torch.Tensor, tethered: torch.Tensor, x_max: float, window: float) -> list[float]:
    """rho_i by the definition: a plain loop over pairs, minimum-image distance in x."""
    x = ends[:, 0].tolist()
    out = []
    for xi in x:
        count = 0
        for xj, is_tethered in zip(x, tethered.tolist()):
            dx = (xi - xj) % x_max
            if is_tethered and min(dx, x_max - dx) <= window / 2:
                count += 1
        out.append(count / window)
    return out


@pytest.mark.parametrize("window", [0.5, 37.0, BAND, 999.9, X_MAX, 5000.0])
def test_tethered_density_vectorized_equals_loop(window):
    g = torch.Generator().manual_seed(5)
    ends = torch.rand(300, 3, generator=g, dtype=torch.float64) * 3 * X_MAX - X_MAX  # x in [-x_max, 2 x_max)
    tethered = torch.rand(300, generator=g) < 0.4
    fast = tethered_density(ends, tethered, X_MAX, window)
    assert fast.tolist() == pytest.approx(density_loop(ends, tethered, X_MAX, window), abs=1e-15)
    assert float(fast.max()) > 0


def test_tethered_density_on_a_lattice_and_without_tethers():
    x = torch.cat([torch.arange(100) * 10.0, torch.arange(100) * 10.0 + 5]).double()  # tethered at 0, 10, ..
    fil = make(200, torch.tensor([TETHERED] * 100 + [UNTETHERED] * 100), x=x)
    rho = tethered_density(fil.ends, fil.tethered, X_MAX, 100.0)
    assert torch.equal(rho[100:], torch.full((100,), 0.1, dtype=torch.float64))  # 10 tethered ends in 100 nm
    assert torch.equal(tethered_density(fil.ends, torch.zeros(200, dtype=torch.bool), X_MAX, 100.0),
                       torch.zeros(200, dtype=torch.float64))


# ---------------------------------------------------------------------- branch directions
PARENTS = [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, -1.0), (1.0, 1.0, 1.0), (0.95, 0.1, 0.0)]


@pytest.mark.parametrize("parent", PARENTS)
def test_branch_angle_exact_and_azimuth_uniform(parent):
    g = torch.Generator().manual_seed(11)
    f = torch.tensor(parent, dtype=torch.float64)
    f = f / f.norm()
    theta = math.radians(70.0)
    d = branch_directions(f.expand(12000, 3), theta, g)
    assert torch.allclose(torch.linalg.vector_norm(d, dim=-1), torch.ones(12000, dtype=torch.float64), atol=1e-14)
    assert torch.allclose(angle_between(f.expand_as(d), d), torch.full((12000,), theta, dtype=torch.float64),
                          atol=1e-12)
    e1 = torch.linalg.cross(f, torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64))  # the test's own frame
    e1 = e1 / e1.norm()
    e2 = torch.linalg.cross(f, e1)
    phi = torch.atan2(d @ e2, d @ e1)
    assert chi_square_uniform(phi) < CHI2_11_999


def test_branch_directions_kept_to_a_plane():
    g = torch.Generator().manual_seed(12)
    theta = math.radians(70.0)
    mothers = torch.nn.functional.normalize(torch.randn(4000, 3, generator=g, dtype=torch.float64) *
                                            torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64), dim=-1)
    d = branch_directions(mothers, theta, g, plane_normal=(0.0, 0.0, 1.0), spread=0.0)
    assert float(d[:, 2].abs().max()) < 1e-12  # in the x-y plane
    assert torch.allclose(angle_between(mothers, d), torch.full((4000,), theta, dtype=torch.float64), atol=1e-12)
    left = int((torch.linalg.cross(mothers, d)[:, 2] > 0).sum())
    assert_binomial(left, 4000, 0.5)  # either side, equally likely
    uniform = branch_directions(torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64).expand(12000, 3), theta, g,
                                plane_normal=(0.0, 0.0, 1.0), spread=math.pi / 2)
    assert chi_square_uniform(torch.atan2(uniform[:, 2], uniform[:, 1])) < CHI2_11_999
    along = branch_directions(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64), theta, g,
                              plane_normal=(0.0, 0.0, 1.0), spread=0.0)
    assert float(angle_between(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64), along)) == \
        pytest.approx(theta, abs=1e-12)


# ---------------------------------------------------------------------- angles
def test_mean_azimuth_of_the_uncapped():
    a = torch.tensor([0.3, -0.5, 0.2, 1.2], dtype=torch.float64)
    directions = torch.stack([torch.zeros(4, dtype=torch.float64), torch.cos(a), torch.sin(a)], dim=1)
    directions[2, 1] *= -1  # pointing backwards: arcsin(f_z / |(f_y, f_z)|) still gives 0.2
    directions = torch.cat([directions, torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)])  # no azimuth
    uncapped = torch.tensor([True, True, True, False, True])
    assert float(mean_azimuth(directions, uncapped)) == pytest.approx((0.3 - 0.5 + 0.2) / 3, abs=1e-15)
    assert float(mean_azimuth(directions, torch.zeros(5, dtype=torch.bool))) == 0.0
    assert float(mean_azimuth(directions[4:], torch.ones(1, dtype=torch.bool))) == 0.0


def test_orientation_angles_from_plus_y():
    directions = torch.tensor([[0, 1, 0], [1, 1, 0], [1, 0, 0], [-1, 1, 0], [0, -1, 0], [1, 1, 5], [0, 0, 1]],
                              dtype=torch.float64)
    angles = orientation_angles(directions)
    assert angles[:6].tolist() == pytest.approx([0, 45, 90, -45, 180, 45], abs=1e-12)
    assert math.isnan(float(angles[6]))


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize("field,value", [("p_cap", -1.0), ("k_br_max", math.nan), ("k_tether", math.inf),
                                         ("k_p_max", -120.0), ("f_max", -2.0), ("f_stall", math.inf),
                                         ("f_max", 0.0), ("branch_angle", 0.0), ("branch_angle", 180.0),
                                         ("branch_angle", -70.0), ("substep_limit", 0.0), ("kT", math.nan),
                                         ("branch_plane", (0.0, 0.0, 0.0)), ("branch_spread", 91.0)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ActinConfig(**{field: value})
    with pytest.raises(SceneError) as err:
        ActinConfig.from_dict({field: value})
    assert err.value.path == field


def test_every_default_names_its_source_or_says_estimate():
    sourced = re.compile(r"\([^()]*(estimate|derived|\d{4}|sources|Vavylonis|300 K)[^()]*\)")
    for name, field in ActinConfig.model_fields.items():
        assert sourced.search(field.description or ""), f"{name}: {field.description!r}"


def test_config_refuses_unknown_keys_and_is_frozen():
    with pytest.raises(SceneError, match="did you mean 'p_cap'"):
        ActinConfig.from_dict({"p_capping": 1.0})
    with pytest.raises(ValueError):
        ActinConfig().p_cap = 2.0


@pytest.mark.parametrize("kwargs,message", [
    ({"ends": torch.zeros(0, 3), "directions": torch.zeros(0, 3)}, "ends must hold at least one filament"),
    ({"ends": torch.zeros(5, 3), "directions": torch.ones(4, 3)},
     r"directions must have shape \(5, 3\), one per filament, got \(4, 3\)"),
    ({"ends": torch.zeros(2, 3), "directions": torch.tensor([[1.0, 0, 0], [0, 0, 0]])}, "directions must be non-zero"),
    ({"ends": torch.tensor([[0.0, math.nan, 0]]), "directions": torch.ones(1, 3)}, "ends contains NaN"),
    ({"ends": torch.zeros(2, 2), "directions": torch.ones(2, 3)}, r"ends must have shape \(\*, 3\)"),
    ({"ends": torch.zeros(1, 3), "directions": torch.tensor([[1.0, math.inf, 0]])}, "directions contains NaN"),
    ({"ends": torch.zeros(2, 3), "directions": torch.ones(2, 3), "status": [0, 3]}, "status must be"),
    ({"ends": torch.zeros(2, 3), "directions": torch.ones(2, 3), "status": [0, 1, 1]},
     r"status must have shape \(2,\)"),
    ({"ends": torch.zeros(2, 3), "directions": torch.ones(2, 3), "ids": [3, 3]}, "ids must be unique"),
    ({"ends": torch.zeros(2, 3), "directions": torch.ones(2, 3), "parents": [-2, 0]}, "parents must be"),
    ({"ends": torch.zeros(2, 3), "directions": torch.ones(2, 3), "birth": [0.0, math.nan]}, "birth contains NaN"),
])
def test_bad_filaments_name_the_field(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Filaments(**kwargs)
