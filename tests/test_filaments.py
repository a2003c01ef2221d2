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
from torch.overrides import TorchFunctionMode

from torchmembrane.config import SceneError
from torchmembrane.filaments import (CAPPED, TETHERED, UNTETHERED, ActinConfig, Filaments, branch_directions,
                                     event_probability, filament_step, mean_azimuth, orientation_angles,
                                     polymerization_rate, substeps_needed, tethered_density)
from torchmembrane.filaments.growth import ContactLaw, optimal_growth
from torchmembrane.filaments.rates import contact_force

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


def contact(fil: Filaments, force=0.0, distance=0.0, in_band=True, normal=Y) -> dict:
    """Per-filament membrane inputs, each a scalar for all or a tensor (F,)."""
    like, n = fil.ends, len(fil)

    def rows(value, dtype=like.dtype):
        return torch.as_tensor(value, dtype=dtype, device=like.device).expand(n).clone()

    return {"forces": rows(force), "distances": rows(distance), "in_band": rows(in_band, torch.bool),
            "normals": torch.as_tensor(normal, dtype=like.dtype, device=like.device).expand(n, 3).clone()}


def step(fil: Filaments, config: ActinConfig, *, seed=0, generator=None, dt=0.1, t=0.0, **membrane):
    generator = generator or torch.Generator(device=fil.ends.device).manual_seed(seed)
    return filament_step(fil, **contact(fil, **membrane), dt=dt, t=t, config=config, x_max=X_MAX,
                         generator=generator, band_width=BAND)


def plane_membrane(fil: Filaments) -> dict:
    """A flat membrane y = 100 nm (outward normal +y) with the band |z| < 50 nm, as the lead's would give.

    d = 100 - y; an end beyond it pushes with 1 pN/nm, a tethered one inside is pulled with 2 pN/nm.
    """
    d = 100.0 - fil.ends[:, 1]
    force = torch.where(fil.tethered, -2.0 * d.clamp_min(0), (-d).clamp_min(0))
    normals = torch.zeros_like(fil.ends)
    normals[:, 1] = 1
    return {"forces": force, "normals": normals, "distances": d, "in_band": fil.ends[:, 2].abs() < 50}


def network(n: int, seed: int = 0, dtype=torch.float64, device="cpu") -> Filaments:
    """n filaments of random status and direction near the plane membrane."""
    g = torch.Generator().manual_seed(seed)
    ends = torch.rand(n, 3, generator=g, dtype=torch.float64) * torch.tensor([X_MAX, 110.0, 120.0]) - \
        torch.tensor([0.0, 0.0, 60.0])
    directions = torch.randn(n, 3, generator=g, dtype=torch.float64)
    status = torch.randint(0, 3, (n,), generator=g)
    return Filaments(ends, directions, status, dtype=dtype, device=device)


def plane_step(fil: Filaments, config: ActinConfig, generator, t=0.0, dt=0.1):
    return filament_step(fil, **plane_membrane(fil), dt=dt, t=t, config=config, x_max=X_MAX, generator=generator,
                         band_width=BAND)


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


# ---------------------------------------------------------------------- polymerization
def test_polymerization_is_the_euler_step_with_its_force_dependence():
    config = quiet()
    fil = make(4)
    start = fil.ends.clone()
    force = torch.tensor([0.0, config.f_stall, 0.5, -1.0], dtype=torch.float64)
    total = sum(step(fil, config, force=force, in_band=False, t=0.1 * k).polymerized for k in range(5))
    k_p = polymerization_rate(force, torch.full_like(force, config.monomer_length), config.k_p_max, config.gamma,
                              config.f_stall, config.kT)
    grown = fil.ends - start
    assert torch.allclose(grown[:, 1], 5 * k_p * config.monomer_length * 0.1, rtol=1e-13, atol=0)
    assert float(grown[:, [0, 2]].abs().max()) == 0
    assert grown[0, 1] / (config.k_p_max * config.monomer_length * 0.5) == pytest.approx(0.9707, abs=1e-4)
    assert grown[1, 1] / (config.k_p_max * config.monomer_length * 0.5) == pytest.approx(0.0293, abs=1e-4)
    assert total == pytest.approx(float(grown[:, 1].sum()), rel=1e-13)


def test_polymerization_does_not_depend_on_the_substeps():
    force = torch.tensor([0.0, 0.4, 2.0])
    many, one = make(3), make(3)
    counts = step(many, quiet(k_tether=50.0), in_band=False, force=force)  # k_tether sets 50 sub-steps
    assert counts.substeps == 50 and step(one, quiet(), in_band=False, force=force).substeps == 1
    assert torch.allclose(many.ends, one.ends, rtol=1e-13, atol=0)


def test_the_contact_force_is_minus_the_derivative_of_the_push_and_tether_energies():
    from torchmembrane.energies.contact import push_penalty, tether_energy

    d = torch.linspace(-5.0, 5.0, 101, dtype=torch.float64).requires_grad_()
    tethered = torch.arange(101) % 2 == 0
    energy = push_penalty(d, 1.5) + torch.where(tethered, tether_energy(d, 2.0, 3.0), torch.zeros_like(d))
    (grad,) = torch.autograd.grad(energy.sum(), d)
    force = contact_force(d.detach(), tethered, mu_push=1.5, mu_tether=2.0, f_max=3.0)
    assert torch.allclose(force, -grad, rtol=1e-14, atol=0)
    assert torch.equal(contact_force(d.detach(), tethered, mu_push=1.5, mu_tether=None, f_max=math.inf),
                       3.0 * (-d.detach()).clamp_min(0))


def _law(mu_push=1.0, mu_tether=1.0, f_max=2.0):
    return ContactLaw(mu_push, mu_tether, f_max)


def test_implicit_growth_far_from_the_membrane_is_the_explicit_step():
    config = quiet()
    explicit, implicit = make(5), make(5)
    far = torch.linspace(40.0, 400.0, 5, dtype=torch.float64)  # d >= 40 nm: the end never reaches the membrane
    step(explicit, config, distance=far, in_band=False)
    filament_step(implicit, **contact(implicit, distance=far, in_band=False), dt=0.1, t=0.0, config=config,
                  x_max=X_MAX, generator=torch.Generator().manual_seed(0), band_width=BAND, force_law=_law())
    assert torch.allclose(implicit.ends, explicit.ends, rtol=1e-13, atol=1e-12)
    assert float(explicit.ends[:, 1].min()) == pytest.approx(config.k_p_max * config.monomer_length * 0.1 * 0.9707,
                                                               rel=1e-4)


def test_implicit_growth_solves_its_equation_and_stalls_at_the_membrane():
    import scipy.optimize

    config = quiet()
    l, h = config.monomer_length, 0.1
    distance = torch.tensor([0.0, 3.0, 0.0, 0.0, 3.0], dtype=torch.float64)
    cosine = torch.tensor([1.0, 1.0, 0.5, -0.3, 1.0], dtype=torch.float64)
    tethered = torch.tensor([False, False, False, False, True])
    law = _law()
    g, _ = optimal_growth(law, distance, tethered, cosine, h, config)
    for i in range(5):  # each root found another way, by Brent's method on the scalar equation
        def residual(x, i=i):
            x = torch.tensor([x], dtype=torch.float64)
            force = law.force(distance[i:i + 1] - x * cosine[i], tethered[i:i + 1])
            return float(x - h * l * polymerization_rate(force, l * cosine[i:i + 1], config.k_p_max, config.gamma,
                                                         config.f_stall, config.kT))
        assert float(g[i]) == pytest.approx(scipy.optimize.brentq(residual, 0.0, h * l * config.k_p_max,
                                                                  xtol=1e-14), abs=1e-11)
    free = h * l * config.k_p_max  # 32.4 nm: how far the explicit step would push an end into the membrane
    force = law.force(distance - g * cosine, tethered)
    assert 0.5 * config.f_stall < float(force[0]) < 1.5 * config.f_stall and float(g[0]) < 2.0  # stalled
    assert 3.0 < float(g[1]) < 3.0 + float(g[0])  # 3 nm free, then into the membrane, less deep: its force
    # must slow a growth of over 3 nm in the step, not of g[0]
    zero = torch.zeros(1, dtype=torch.float64)  # growing away from the membrane: no force, the explicit growth
    assert float(g[3]) == pytest.approx(float(h * l * polymerization_rate(zero, l * cosine[3:4], config.k_p_max,
                                                                          config.gamma, config.f_stall, config.kT)),
                                        rel=1e-12)
    assert float(g[0]) < 0.1 * free
    assert float(g[4]) == pytest.approx(float(g[1]), abs=1e-10)  # a tether does not act past the membrane


def test_the_implicit_growth_of_a_step_follows_the_substeps_and_the_stiffness():
    config = quiet(k_tether=50.0)  # 50 sub-steps
    out = []
    for law in (_law(mu_push=1.0), _law(mu_push=10.0)):
        fil = make(3)
        filament_step(fil, **contact(fil, distance=0.0, in_band=False), dt=0.1, t=0.0, config=config, x_max=X_MAX,
                      generator=torch.Generator().manual_seed(0), band_width=BAND, force_law=law)
        out.append(float(fil.ends[0, 1]))
    assert out[1] < out[0] < 2.0  # a stiffer membrane lets the end in less


# ---------------------------------------------------------------------- random events: counts against rates
def test_branching_count_matches_its_rate():
    n, k, dt = 20000, 5.0, 0.1  # k dt = 0.5 in one sub-step (substep_limit 10)
    fil = make(n)
    counts = step(fil, quiet(k_br_max=k, substep_limit=10.0), dt=dt, in_band=False)
    assert counts.substeps == 1 and counts.branched == len(fil) - n
    mothers = torch.unique(fil.parents[n:]).numel()
    assert_binomial(mothers, n, 1 - math.exp(-k * dt))  # P(at least one branch) = 1 - exp(-k dt)
    assert_poisson(counts.branched, n * k * dt)  # and the number of branches is Poisson(k dt)


def test_only_ends_near_the_membrane_branch_with_a_branch_distance():
    n, k, dt = 20000, 5.0, 0.1
    fil = make(n)
    distance = torch.where(torch.arange(n) % 2 == 0, 3.0, 30.0).double()  # every other end far inside
    config = quiet(k_br_max=k, substep_limit=10.0, branch_distance=10.0, k_p_max=0.0)  # no growth: d stays
    step(fil, config, dt=dt, in_band=False, distance=distance)
    mothers = torch.unique(fil.parents[n:])
    assert bool((mothers % 2 == 0).all())  # ids are 0 .. n - 1: no far end branched
    assert_binomial(mothers.numel(), n // 2, 1 - math.exp(-k * dt))


def test_branching_rate_falls_with_the_tethered_density():
    x = torch.cat([torch.arange(100) * 10.0, torch.arange(100) * 10.0 + 5]).double()
    status = torch.tensor([TETHERED] * 100 + [UNTETHERED] * 100)
    trials, mothers = 0, 0
    for seed in range(40):
        fil = make(200, status, x=x)
        step(fil, quiet(k_br_max=10.0, n_ref=10.0, density_window=100.0, substep_limit=10.0), seed=seed,
             distance=50.0)
        trials += 100
        mothers += torch.unique(fil.parents[200:]).numel()
    # rho L / n_ref = (10 / 100 nm)(300 nm)/10 = 3: k_br = 10 / 4 s^-1
    assert_binomial(mothers, trials, 1 - math.exp(-2.5 * 0.1))


@pytest.mark.parametrize("limit", [10.0, 0.1])
@pytest.mark.parametrize("p_dt", [0.5, 3.0])
def test_capping_probability_exact_with_and_without_substeps(limit, p_dt):
    n = 20000
    fil = make(n)
    counts = step(fil, quiet(p_cap=p_dt / 0.1, substep_limit=limit), in_band=False)
    assert counts.substeps == max(1, round(p_dt / limit))
    assert counts.capped == int(fil.capped.sum())
    assert_binomial(counts.capped, n, 1 - math.exp(-p_dt))


@pytest.mark.parametrize("limit", [10.0, 0.1])
def test_tethering_probability_exact_with_and_without_substeps(limit):
    n = 20000
    fil = make(n)
    counts = step(fil, quiet(k_tether=20.0, k_p_max=0.0, substep_limit=limit))
    assert counts.tethered == int(fil.tethered.sum())
    assert_binomial(counts.tethered, n, 1 - math.exp(-2.0))


@pytest.mark.parametrize("limit", [10.0, 0.1])
def test_tethering_and_capping_compete_exactly(limit):
    """An end that may tether (k_t) or be capped (p) tethers with probability k_t/(k_t + p) (1 - e^(-(k_t + p) dt))."""
    n, k_t, p, dt = 20000, 10.0, 5.0, 0.3
    fil = make(n)
    counts = step(fil, quiet(k_tether=k_t, p_cap=p, k_p_max=0.0, substep_limit=limit), dt=dt)
    any_event = 1 - math.exp(-(k_t + p) * dt)
    assert_binomial(counts.tethered, n, k_t / (k_t + p) * any_event)
    assert_binomial(counts.capped, n, p / (k_t + p) * any_event)


def test_branch_angle_in_the_step_is_exact():
    fil = make(500, direction=(0.3, 0.9, -0.2))
    step(fil, quiet(k_br_max=5.0, branch_angle=74.5))
    daughters = fil.parents >= 0
    mothers = fil.directions[fil.parents[daughters]]  # initial ids are row indices
    assert int(daughters.sum()) > 100
    assert torch.allclose(angle_between(mothers, fil.directions[daughters]),
                          torch.full((int(daughters.sum()),), math.radians(74.5), dtype=torch.float64), atol=1e-12)


# ---------------------------------------------------------------------- every state transition
def test_tethered_becomes_untethered_by_force():
    config = quiet()
    fil = make(3, TETHERED)
    force = torch.tensor([-(config.f_max + 0.01), -(config.f_max - 0.01), 1.0], dtype=torch.float64)
    counts = step(fil, config, force=force)
    assert fil.status.tolist() == [UNTETHERED, TETHERED, TETHERED]
    assert (counts.untethered_force, counts.untethered_band) == (1, 0)
    assert counts.events[0].kind == "untether" and counts.events[0].data == {"count": 1, "force": 1, "band": 0,
                                                                             "ids": [0]}


def test_tethered_becomes_untethered_out_of_the_band():
    fil = make(3, TETHERED)
    counts = step(fil, quiet(), in_band=torch.tensor([False, True, False]))
    assert fil.status.tolist() == [UNTETHERED, TETHERED, UNTETHERED]
    assert (counts.untethered_force, counts.untethered_band) == (0, 2)


def test_a_broken_tether_does_not_reform_in_its_substep_and_stops_pulling():
    config = quiet(k_tether=1e3, substep_limit=1e3, k_p_max=0.0)  # tethering is certain, one sub-step of 0.1 s
    fil = make(1, TETHERED)
    step(fil, config, force=-(config.f_max + 1))
    assert fil.status.tolist() == [UNTETHERED]
    fil = make(1, TETHERED)
    three = quiet(k_tether=1e3, substep_limit=100.0 / 3, k_p_max=0.0)
    counts = step(fil, three, force=-(config.f_max + 1))
    assert counts.substeps == 3 and (counts.untethered_force, counts.tethered) == (1, 1)
    assert fil.status.tolist() == [TETHERED]  # re-tethered in sub-step 2, not broken again by the old pull in 3


def test_untethered_becomes_tethered_only_in_the_band_and_near():
    fil = make(4)
    step(fil, quiet(k_tether=1e3, substep_limit=1e3, k_p_max=0.0),
         in_band=torch.tensor([True, True, False, True]),
         distance=torch.tensor([0.0, -2.7, 0.0, 2.71], dtype=torch.float64))
    assert fil.status.tolist() == [TETHERED, TETHERED, UNTETHERED, UNTETHERED]


@pytest.mark.parametrize("direction,expected", [(Y, 1 - math.exp(-2.0)), ((0.0, -1.0, 0.0), 0.0)])
def test_tethering_sees_the_distance_follow_the_growing_end(direction, expected):
    """d = 3.7 nm > capture (2.7 nm); growing 3.14 nm a sub-step along n, the end passes |d| <= 2.7 twice."""
    n = 2000
    fil = make(n, direction=direction)
    counts = step(fil, quiet(k_tether=100.0, substep_limit=1.0), distance=3.7, dt=0.1)
    assert counts.substeps == 10
    if expected:
        assert_binomial(counts.tethered, n, expected)
    else:
        assert counts.tethered == 0


def test_untethered_becomes_capped_and_capped_stays_capped_without_growing():
    fil = make(2, torch.tensor([UNTETHERED, CAPPED]))
    step(fil, quiet(p_cap=1e3, substep_limit=1e3), in_band=False)
    assert fil.status.tolist() == [CAPPED, CAPPED]
    capped = fil.ends.clone()
    counts = step(fil, ActinConfig(k_br_max=50.0, p_cap=50.0, k_tether=50.0), distance=0.0)
    assert torch.equal(fil.ends, capped) and fil.status.tolist() == [CAPPED, CAPPED] and len(fil) == 2
    assert counts.polymerized == 0 and counts.events == []


def test_tethered_neither_branches_nor_caps_but_grows():
    fil = make(50, TETHERED)
    start = fil.ends.clone()
    counts = step(fil, ActinConfig(k_br_max=50.0, p_cap=50.0), distance=0.0)
    assert fil.tethered.all() and len(fil) == 50 and counts.branched == counts.capped == 0
    assert bool((fil.ends[:, 1] > start[:, 1]).all())


# ---------------------------------------------------------------------- the seam
def test_a_branch_across_the_seam_wraps_and_keeps_ids_and_parents():
    x = torch.tensor([X_MAX - 0.1, 500.0], dtype=torch.float64)
    fil = make(2, direction=(1.0, 0.0, 0.0), x=x, ids=[41, 7])
    config = quiet(k_br_max=500.0, substep_limit=100.0)  # one sub-step of 0.01 s, k h = 5 branches on average
    counts = step(fil, config, dt=0.01, t=3.0)
    grown = 0.5 * config.k_p_max * config.monomer_length * 0.01  # n . f = 0: k_p = k_p,max / 2; 1.62 nm
    new = slice(2, len(fil))
    assert counts.branched == len(fil) - 2 > 0 and counts.polymerized == pytest.approx(2 * grown, rel=1e-13)
    assert float(fil.ends[0, 0]) == pytest.approx(grown - 0.1, abs=1e-9)  # over the seam, wrapped
    mothers = fil.parents[new]
    assert set(mothers.tolist()) <= {41, 7} and 41 in mothers.tolist()
    assert fil.ids[new].tolist() == list(range(42, 42 + counts.branched))
    at_seam = mothers == 41
    assert torch.equal(fil.ends[new][at_seam], fil.ends[0].expand(int(at_seam.sum()), 3))
    assert torch.equal(fil.birth[new], torch.full((counts.branched,), 3.0 + 0.01, dtype=torch.float64))
    for k in range(2):
        step(fil, config, dt=0.01, t=3.01 + 0.01 * k, seed=k + 1)
    x = fil.ends[:, 0]
    assert bool(((x >= 0) & (x < X_MAX)).all()) and torch.unique(fil.ids).numel() == len(fil)
    assert bool(torch.isin(fil.parents[2:], fil.ids).all())


# ---------------------------------------------------------------------- repeatability
def run_network(fil: Filaments, generator, steps: int, t0: float = 0.0) -> list:
    return [plane_step(fil, ActinConfig(k_br_max=2.0, p_cap=1.0), generator, t=t0 + 0.1 * k) for k in range(steps)]


def test_a_seed_repeats_the_steps_bitwise():
    runs = []
    for _ in range(2):
        fil = network(200, seed=2)
        counts = run_network(fil, torch.Generator().manual_seed(9), 12)
        runs.append((fil.state(), counts))
    (a, counts_a), (b, counts_b) = runs
    assert counts_a == counts_b
    assert all(torch.equal(a[name], b[name]) for name in a)
    kinds = {e.kind for c in counts_a for e in c.events}
    assert kinds == {"tether", "untether", "cap", "branch"}  # every event happened


def test_state_and_generator_round_trip_repeat_the_run():
    fil, g = network(200, seed=3), torch.Generator().manual_seed(4)
    run_network(fil, g, 5)
    saved, g_state = fil.state(), g.get_state()
    straight = run_network(fil, g, 5, t0=0.5)
    resumed, g2 = make(1), torch.Generator()
    resumed.load_state(saved)
    g2.set_state(g_state)
    assert run_network(resumed, g2, 5, t0=0.5) == straight
    assert all(torch.equal(value, resumed.state()[name]) for name, value in fil.state().items())


# ---------------------------------------------------------------------- dtype, device, size
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_step_follows_dtype_and_device(device, dtype):
    fil = network(300, dtype=dtype, device=device)
    counts = run_network(fil, torch.Generator(device=device).manual_seed(1), 3)
    assert sum(c.branched for c in counts) > 0
    for name in ("ends", "directions", "birth"):
        assert getattr(fil, name).dtype == dtype and getattr(fil, name).device.type == device
    assert fil.status.dtype == torch.int8 and fil.ids.device.type == device
    assert bool(torch.isfinite(fil.ends).all())
    norms = torch.linalg.vector_norm(fil.directions, dim=-1)
    assert torch.allclose(norms, torch.ones_like(norms), atol=1e-6)


def test_float32_grows_as_float64():
    lengths = []
    for dtype in (torch.float32, torch.float64):
        fil = make(3, dtype=dtype)
        step(fil, quiet(), force=torch.tensor([0.0, 0.7, 1.5]), in_band=False)
        lengths.append(fil.ends[:, 1].double())
    assert torch.allclose(lengths[0], lengths[1], rtol=1e-6)


class CountCalls(TorchFunctionMode):
    """Counts the torch functions and tensor methods called inside it."""

    def __init__(self):
        super().__init__()
        self.calls = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        self.calls += 1
        return func(*args, **(kwargs or {}))


def test_ten_thousand_filaments_take_a_vectorized_step():
    calls = {}
    for n in (100, 10000):
        fil = network(n, seed=6)
        with CountCalls() as counter:
            counts = plane_step(fil, ActinConfig(k_br_max=2.0), torch.Generator().manual_seed(0))
        calls[n] = counter.calls
        assert counts.substeps == 10 and len(fil) == n + counts.branched
    assert counts.branched > 0 and counts.capped > 0 and counts.tethered > 0
    assert calls[10000] < 1.5 * calls[100]  # a loop over filaments would call torch 100 times more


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


@pytest.mark.parametrize("change,message", [
    ({"forces": torch.zeros(2)}, r"forces must have shape \(3,\)"),
    ({"distances": torch.tensor([0.0, math.nan, 0.0])}, "distances contains NaN"),
    ({"normals": torch.zeros(3, 2)}, r"normals must have shape \(3, 3\)"),
    ({"in_band": torch.ones(3)}, "in_band must be a bool mask"),
    ({"dt": -0.1}, "dt must be >= 0"),
    ({"x_max": 0.0}, "x_max must be > 0"),
    ({"band_width": math.inf}, "band_width must be finite"),
])
def test_bad_step_input_names_the_argument(change, message):
    fil = make(3)
    args = {**contact(fil), "dt": 0.1, "t": 0.0, "config": ActinConfig(), "x_max": X_MAX,
            "generator": torch.Generator().manual_seed(0), "band_width": BAND, **change}
    with pytest.raises((ValueError, TypeError), match=message):
        filament_step(fil, **args)
