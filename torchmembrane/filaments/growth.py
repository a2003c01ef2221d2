"""Coupled growth: the filaments' polymerization of a step solved together with the membrane.

Shape legend: M obstacles (the barbed ends inside the piece, filaments.process).

The paper's splitting grows every uncapped end by k_p(F) l dt at the force F of the step's
start, then solves the membrane: a free end near the membrane grows 32 nm into it in one
0.1 s step, where the push penalty holds it with tens of pN, far above its stall force.
Here the growth g_i of each uncapped end over the step is an unknown of the quasistatic
problem instead, with the dissipation potential of the force-velocity law,

    Psi(g) = -c (F_stall / 2) g - (kT / (gamma l)) dt I(g / dt),
    I(v)   = v_max ln v_max - (v_max - v) ln(v_max - v) - v ln v,     v_max = l k_p,max,

c = n . f the end's direction along the membrane normal (frozen for the step, as the
filament step's tangent plane).  Psi is convex (Psi'' = kT v_max / (gamma l dt v (v_max - v))),
and the stationarity of e(d - c g) + Psi(g) in g, with e the push and tether energy of the
end at distance d, is

    Psi'(g) = c e'(d - c g)   <=>   g / dt = l k_p(F),  F = -e'(d - c g),

the paper's rate law at the force of the grown end: backward Euler, coupled to the membrane.
g is eliminated per end: :func:`optimal_growth` solves the scalar equation by a safeguarded
Newton iteration in the logit of g (vectorized over the ends), and the term's energy is

    E_i(d) = e(d - c g~(d)) + Psi(g~(d)) - e(d),   g~(d) = g* + s (d - d0),  s = dg*/dd,

added to the plain push and tether terms (so their sum is the coupled energy).  With the
linear surrogate g~, autograd gives the exact value, gradient e'(d - c g*) (the envelope
theorem) and second derivative e'' Psi'' / (Psi'' + c^2 e'') (a filament in series with the
membrane) at the evaluation point, so Newton's exact Hessian holds (tests/test_growth.py).
The elimination is taken in steps: the obstacles of the coupled ends stand at F + g f, g the
growth taken so far, and at every freeze of the solve (Effect.before_freeze) g grows by the
x* that the last minimization left, the obstacles move and their contacts are projected
again, so that at the fixed point x* = 0 and the contacts are those of the grown ends.
After the step's solve :class:`GrowthProcess` makes the obstacles' positions the ends and
switches the term off until the next step.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from ..effects.base import Effect
from ..energies.base import EnergyInputs, required
from ..energies.contact import push_penalty, tether_energy
from ..process import Event, Process, StepContext
from .config import ActinConfig
from .rates import contact_force

U_LOW, U_HIGH = -700.0, 37.0  # optimal_growth's bracket in the logit u: sigma(-700) = 1e-304, sigma(37) = 1 - 1e-16
NEWTON_ITERATIONS = 100  # at most; a Newton step that leaves the bracket bisects it (737 / 2^50 ~ 1e-12)
NEWTON_TOL = 1e-12  # stop once every step in u is below this, relative to 1 + |u| (the next would be ~1e-24)


def _entropy(v: torch.Tensor, v_max: float) -> torch.Tensor:
    """I(v) = v_max ln v_max - (v_max - v) ln(v_max - v) - v ln v (0 at v = 0 and v = v_max)."""
    return math.log(v_max) * v_max - torch.xlogy(v_max - v, v_max - v) - torch.xlogy(v, v)


def dissipation(g: torch.Tensor, cosine: torch.Tensor, dt: float, config: ActinConfig) -> torch.Tensor:
    """Psi(g) (M,), pN nm, for growths g (M,) in [0, dt v_max] (module docstring).

    g is clamped to just inside that range: the growth of an end that grew all its step, or of a
    stalled one (v ~ 1e-30 nm/s under tens of pN), is not representable beside the growth already
    taken, and base + x rounds onto or past an end of the range, where the entropy's logarithm or
    its derivative is not finite (a 17 x 33 lamellipodium run stopped on such a NaN).  Psi is
    continuous there, so the value moves by nothing measurable (tests/test_growth.py).
    """
    l, v_max = config.monomer_length, config.monomer_length * config.k_p_max
    span = dt * v_max
    g = g.clamp(span * 1e-300, span * (1.0 - 1e-15))
    return -cosine * (0.5 * config.f_stall) * g - (config.kT / (config.gamma * l)) * dt * _entropy(g / dt, v_max)


def dissipation_slope(g: torch.Tensor, cosine: torch.Tensor, dt: float, config: ActinConfig) -> torch.Tensor:
    """Psi'(g) = -c F_stall / 2 - kT / (gamma l) ln((v_max - v) / v), v = g / dt (M,), pN."""
    l, v_max = config.monomer_length, config.monomer_length * config.k_p_max
    v = g / dt
    return -cosine * (0.5 * config.f_stall) - (config.kT / (config.gamma * l)) * torch.log((v_max - v) / v)


def dissipation_curvature(g: torch.Tensor, dt: float, config: ActinConfig) -> torch.Tensor:
    """Psi''(g) = kT v_max / (gamma l dt v (v_max - v)) (M,), pN/nm."""
    l, v_max = config.monomer_length, config.monomer_length * config.k_p_max
    v = g / dt
    return config.kT * v_max / (config.gamma * l * dt * v * (v_max - v))


class ContactLaw:
    """The push and tether energy e(d) of one end at distance d, with e' and e'' (energies.contact).

    Args:
        mu_push: the push penalty's weight, pN/nm (0: no push effect).
        mu_tether, f_max: the tether spring and its cap (mu_tether None: no tether effect).
    """

    def __init__(self, mu_push: float, mu_tether: float | None, f_max: float):
        self.mu_push, self.mu_tether, self.f_max = mu_push, mu_tether, f_max

    def energy(self, d: torch.Tensor, tethered: torch.Tensor) -> torch.Tensor:
        e = push_penalty(d, self.mu_push)
        if self.mu_tether is not None:
            e = e + torch.where(tethered, tether_energy(d, self.mu_tether, self.f_max), torch.zeros_like(d))
        return e

    def force(self, d: torch.Tensor, tethered: torch.Tensor) -> torch.Tensor:
        """-e'(d) (M,), the end's force on the membrane, pN (> 0 pushes; rates.contact_force)."""
        return contact_force(d, tethered, self.mu_push, self.mu_tether, self.f_max)

    def slope(self, d: torch.Tensor, tethered: torch.Tensor) -> torch.Tensor:
        """e'(d) (M,), pN."""
        return -self.force(d, tethered)

    def cap_distance(self, d: torch.Tensor, tethered: torch.Tensor) -> torch.Tensor:
        """(M,) the distance F_max / k at which a tethered end's tether lets go (e' falls to 0), inf elsewhere."""
        inf = torch.full_like(d, math.inf)
        if self.mu_tether is None:
            return inf
        return torch.where(tethered, self.f_max / self.mu_tether, inf)

    def curvature(self, d: torch.Tensor, tethered: torch.Tensor) -> torch.Tensor:
        """e''(d) (M,), pN/nm."""
        c = torch.where(d < 0, 2 * self.mu_push, 0.0).to(d)
        if self.mu_tether is not None:
            stretched = tethered & (d > 0) & (self.mu_tether * d <= self.f_max)
            c = c + torch.where(stretched, self.mu_tether, 0.0).to(d)
        return c


def _balance(law: ContactLaw, u: torch.Tensor, d: torch.Tensor, tethered: torch.Tensor, cosine: torch.Tensor,
             base: torch.Tensor, a: torch.Tensor, b: float, span: float
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """F(u) = a + b u - c e'(d - c (g(u) - base)), k = c^2 e'' and sigma(u) (.., M), g(u) = span sigma(u)
    (:func:`optimal_growth`)."""
    sigma = torch.sigmoid(u)
    s = d - cosine * (span * sigma - base)  # the end's distance after the growth
    return a + b * u - cosine * law.slope(s, tethered), cosine**2 * law.curvature(s, tethered), sigma


def _newton_target(u: torch.Tensor, sigma: torch.Tensor, f: torch.Tensor, stiffness: torch.Tensor, b: float,
                   span: float) -> torch.Tensor:
    """The next iterate of Newton's method for F(u) = 0, taken in u or in g (:func:`optimal_growth`).

    In u, dF/du = b + k span sigma (1 - sigma): where the contact's share k span sigma (1 - sigma)
    is the larger, F is a smoothed step in u, whose tangent overshoots by tens, and is close to
    linear in g, dF/dg = b span / (g (span - g)) + k; there the step is taken in g, g -> g - delta,
    and mapped back exactly: u -> u + ln(1 - delta / g) - ln(1 + delta / (span - g)).
    """
    rest = torch.sigmoid(-u)  # 1 - sigma, precise as sigma -> 1
    contact = stiffness * span * sigma * rest
    in_u = u - f / (b + contact)
    g, room = span * sigma, span * rest  # g and span - g
    delta = f / (b * span / (g * room) + stiffness)
    in_g = u + torch.log1p(-delta / g) - torch.log1p(delta / room)  # NaN where g - delta leaves (0, span)
    return torch.where((contact > b) & torch.isfinite(in_g), in_g, in_u)


def _pieces(law: ContactLaw, d: torch.Tensor, tethered: torch.Tensor, cosine: torch.Tensor, base: torch.Tensor,
            a: torch.Tensor, b: float, span: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Brackets lo, hi (2, M) in u of F's root below (row 0) and above (row 1) the tether's cap.

    F rises on each piece; the cap, where the end's distance d - c (g - base) reaches F_max / k,
    is a downward jump of F by |c| F_max.  Without the cap inside the step's range both rows are
    [U_LOW, U_HIGH].  A piece whose F is >= 0 at its lower end or <= 0 at its upper end has its
    minimum there: its bracket collapses onto that end.
    """
    low, high = torch.full_like(d, U_LOW), torch.full_like(d, U_HIGH)
    f_low, f_high = _balance(law, torch.stack([low, high]), d, tethered, cosine, base, a, b, span)[0]  # F there
    g_cap = base + (d - law.cap_distance(d, tethered)) / cosine  # inf or NaN where no cap can be reached
    inside = torch.isfinite(g_cap) & (g_cap > 0) & (g_cap < span)
    u_cap = torch.where(inside, torch.logit(torch.where(inside, g_cap, 0.5 * span) / span), 0.0)
    # e' just below and above the cap in g: 0 beyond the cap, F_max within it (beyond it for c > 0 at smaller g)
    under = a + b * u_cap - cosine * torch.where(cosine > 0, 0.0, law.f_max).to(d)
    over = a + b * u_cap - cosine * torch.where(cosine > 0, law.f_max, 0.0).to(d)
    lo = torch.stack([low, torch.where(inside, u_cap, low)])
    hi = torch.stack([torch.where(inside, u_cap, high), high])
    f_lo = torch.stack([f_low, torch.where(inside, over, f_low)])
    f_hi = torch.stack([torch.where(inside, under, f_high), f_high])
    at_lo = f_lo >= 0
    at_hi = ~at_lo & (f_hi <= 0)
    return torch.where(at_hi, hi, lo), torch.where(at_lo, lo, hi)


@torch.no_grad()
def optimal_growth(law: ContactLaw, d: torch.Tensor, tethered: torch.Tensor, cosine: torch.Tensor, dt: float,
                   config: ActinConfig, base: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The increment x* (M,) that minimizes phi(x) = e(d - c x) + Psi(base + x), and s = dx*/dd (M,).

    ``base`` (M,) is the growth already taken (default 0), so that base + x lies in (0, dt v_max).
    The unknown is the logit of the total growth g = base + x, u = ln(v / (v_max - v)), v = g / dt,
    in which the dissipation's slope is linear (:func:`dissipation_slope`):

        F(u) = phi'(x) = -c F_stall / 2 + b u - c e'(d - c (g(u) - base)),
        b = kT / (gamma l),   g(u) = span sigma(u),   span = dt v_max.

    F rises with u wherever e is convex (push, the tether below its cap), since
    dF/du = b + c^2 e'' dg/du >= b.  The tether's cap is a downward jump of F (e' falls from
    F_max to 0), with a minimum of phi on either side of it: both are solved for
    (:func:`_pieces`) and the lower taken.  On each piece, in a bracket [lo, hi] that every
    iterate narrows by F's sign, Newton's method runs from the free growth (F = 0 without
    contact, u = c F_stall / (2 b)), in u or in g (:func:`_newton_target`); a step that leaves the
    bracket bisects it.  The brackets start at [U_LOW, U_HIGH], where g is span e^-700 (stalled)
    and span to double precision (the whole step's growth); a root beyond them is clamped there.
    It took 11-14 iterations on 20 000 random ends, and tests/test_growth.py holds it to 20, where
    a bisection in g took 60 and left a stalled end's g at span 2^-60 instead of its e^-240.
    """
    base = torch.zeros_like(d) if base is None else base
    l, v_max = config.monomer_length, config.monomer_length * config.k_p_max
    span, b = dt * v_max, config.kT / (config.gamma * l)
    a = -cosine * (0.5 * config.f_stall)
    lo, hi = _pieces(law, d, tethered, cosine, base, a, b, span)  # (2, M)
    free = (-a / b).expand_as(lo)
    u = torch.where(lo == hi, lo, torch.where((free > lo) & (free < hi), free, 0.5 * (lo + hi)))
    for _ in range(NEWTON_ITERATIONS):
        f, stiffness, sigma = _balance(law, u, d, tethered, cosine, base, a, b, span)
        lo, hi = torch.where(f < 0, u, lo), torch.where(f < 0, hi, u)
        new = torch.where(lo == hi, lo, _newton_target(u, sigma, f, stiffness, b, span))  # a collapsed bracket stays
        done = (new - u).abs() <= NEWTON_TOL * (1.0 + u.abs())  # a last step may round onto lo or hi: taken
        u = torch.where(done | ((new > lo) & (new < hi)), new, 0.5 * (lo + hi))
        if bool(done.all()):  # one host sync an iteration, for about 7 iterations instead of a fixed 60
            break
    g = span * torch.sigmoid(u)  # (2, M)
    value = law.energy(d - cosine * (g - base), tethered) + dissipation(g, cosine, dt, config)
    g = torch.where(value[1] < value[0], g[1], g[0])
    x = g - base
    e2 = law.curvature(d - cosine * x, tethered)
    slope = cosine * e2 / (dissipation_curvature(g, dt, config) + cosine**2 * e2)
    return x, slope


class GrowthTerm(nn.Module):
    """sum over the coupled ends of e(d - c x~) + Psi(g + x~) - Psi(g) - e(d) (module docstring), pN nm.

    The obstacles of the coupled ends stand at their grown positions F + g f; x is the growth
    still to come, eliminated (:func:`optimal_growth`).  Reads ``EnergyInputs.distances`` and
    ``tethered``.  Set by the filament process before each step's solve (:meth:`set_step`);
    :meth:`advance` (at every freeze of the solve) moves the growth g taken so far by x* and
    c = n . f to the current contacts; ``pending`` is False once the step's growth is applied
    (the term is zero).  The attributes are plain, not buffers: between steps the term is off.
    """

    requires = frozenset({"distances", "tethered"})

    def __init__(self, law: ContactLaw, config: ActinConfig):
        super().__init__()
        self.law, self.config = law, config
        self.dt, self.pending = 0.0, False
        self.start = self.directions = self.cosine = self.base = torch.zeros(0, 3, dtype=torch.float64)
        self.coupled = torch.zeros(0, dtype=torch.bool)

    def set_step(self, start: torch.Tensor, directions: torch.Tensor, coupled: torch.Tensor, cosine: torch.Tensor,
                 dt: float) -> None:
        """The coming step: ends F (M, 3), directions f (M, 3), the uncapped mask (M,), c (M,), length dt (s)."""
        self.start, self.directions = start.detach().clone(), directions.detach().clone()
        self.coupled, self.cosine = coupled.detach().clone(), cosine.detach().clone()
        self.base = torch.zeros_like(cosine)
        self.dt, self.pending = float(dt), dt > 0 and self.config.k_p_max > 0

    def increment(self, d: torch.Tensor, tethered: torch.Tensor) -> torch.Tensor:
        """x* (M,) at distances d (M,), zero for the ends that are not coupled, nm."""
        x, _ = optimal_growth(self.law, d.detach(), tethered, self.cosine.to(d), self.dt, self.config, self.base)
        return torch.where(self.coupled, x, torch.zeros_like(x))

    @torch.no_grad()
    def advance(self, d: torch.Tensor, tethered: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        """Take the growth x* at distances d (M,): g += x*; c from the contacts' normals (M, 3); the grown ends (M, 3)."""
        self.base = self.base + self.increment(d, tethered)
        self.cosine = (normals * self.directions).sum(-1)
        return self.start + self.base[:, None] * self.directions

    def forward(self, inputs: EnergyInputs) -> torch.Tensor:
        d = required(inputs, "distances", "GrowthTerm")
        if not self.pending or d.shape[0] == 0:
            return 0.0 * d.sum()
        if self.coupled.shape != d.shape:
            raise ValueError(f"GrowthTerm was set for {self.coupled.shape[0]} ends but got {d.shape[0]} distances")
        tethered = required(inputs, "tethered", "GrowthTerm")
        c, base = self.cosine.to(d), self.base.to(d)
        x0, slope = optimal_growth(self.law, d.detach(), tethered, c, self.dt, self.config, base)
        x = x0 + slope * (d - d.detach())  # value x*, derivative dx*/dd: exact to second order at d
        energy = (self.law.energy(d - c * x, tethered) - self.law.energy(d, tethered)
                  + dissipation(base + x, c, self.dt, self.config) - dissipation(base, c, self.dt, self.config))
        return torch.where(self.coupled, energy, torch.zeros_like(energy)).sum()

    def extra_repr(self) -> str:
        return f"ends={self.coupled.shape[0]}, pending={self.pending}"


class GrowthEffect(Effect):
    """The coupled growth's term (built by simulation.build for ``[filaments] growth = "coupled"``)."""

    name = "growth"
    Config = ActinConfig
    contact_local = True

    def __init__(self, config: ActinConfig, law: ContactLaw):
        self.config = config
        self.terms = {"growth": GrowthTerm(law, config)}

    def before_freeze(self, problem) -> None:
        """At every freeze of the step's solve: take the growth x* the last minimization left, move the obstacles."""
        term = self.term
        if not term.pending or problem.contact is None or problem.contact.params.shape[0] != term.coupled.shape[0]:
            return
        d, normals = problem.contact_distances()
        problem.obstacles.move_to(term.advance(d, problem.obstacles.tethered, normals))


class GrowthProcess(Process):
    """After the step's solve: every coupled end grows by its g* along f; the term switches off.

    It runs first among the "after" processes, so that the tether's rupture sees the grown ends,
    and it reports no event: the membrane is in equilibrium with the grown ends already (the
    coupled gradient is the plain one at d - c g*).
    """

    name = "filament_growth"
    phase = "after"
    order = 5

    def __init__(self, filaments_process, term: GrowthTerm):
        super().__init__()
        self.filaments_process, self.term = filaments_process, term

    def step(self, ctx: StepContext) -> list[Event]:
        term, problem = self.term, ctx.problem
        if not term.pending:
            return []
        process = self.filaments_process
        f, rows = process.filaments, process.rows()
        with torch.no_grad():
            f.ends[rows] = problem.obstacles.points  # the grown ends of the last freeze
        f.wrap(process.x_max)
        term.pending = False
        process.sync_obstacles(problem)
        problem.freeze()  # the contact points of the grown ends
        return []

    def state(self) -> dict[str, torch.Tensor]:
        return {}

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        pass
