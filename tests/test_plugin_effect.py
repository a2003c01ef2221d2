"""The seam works from outside: an effect and a stochastic process defined here alone, run through the CLI.

This file is also the plugin: the scene names it under ``plugins``, so the ``torchmembrane run``
subprocess imports it and its ``register_effect`` runs there too.  Nothing in the package knows
about it.  The effect ``wander`` adds a uniform load (an energy term, a per-point density) and a
process that moves every obstacle by a Gaussian step and splits each with probability
1 - exp(-rate dt) per step, so the number of obstacles grows as the run goes.
"""
from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from torch import nn

from torchmembrane.config import Config, Count, NonNegative, Positive
from torchmembrane.effects import Effect, register_effect
from torchmembrane.energies import integrate
from torchmembrane.energies.base import geometry_of
from torchmembrane.process import Event, Process
from torchmembrane.testing import gradcheck_energy, perturbed_membrane

HERE = Path(__file__).resolve()


# ---------------------------------------------------------------------- the plugin
class UniformLoad(nn.Module):
    """E = rho int z d sigma: a uniform load of rho pN/nm^2 along -z (rho in pN/nm^2)."""

    requires = frozenset()

    def __init__(self, rho: float):
        super().__init__()
        self.rho = rho

    def forward(self, inputs):
        geometry = geometry_of(inputs)
        return self.rho * integrate(geometry.points[:, 2], geometry.weights)


class WanderConfig(Config):
    """[effects.wander]: rho (pN/nm^2), diffusion (nm^2/s), split_rate (1/s), max_obstacles."""

    rho: Positive
    diffusion: NonNegative = 10.0
    split_rate: NonNegative = 4.0
    max_obstacles: Count = 8


class WanderAndSplit(Process):
    """Every obstacle steps by N(0, 2 D dt) per axis in x and y; each splits with probability 1 - exp(-k dt)."""

    name = "wander"
    phase = "before"
    order = 40  # after the prescribed motion

    def __init__(self, config: WanderConfig):
        super().__init__()
        self.config = config
        self.register_buffer("splits", torch.zeros((), dtype=torch.int64))  # checkpointed with the state

    def step(self, ctx):
        obstacles, gen, c = ctx.obstacles, ctx.generator, self.config
        m = len(obstacles)
        noise = torch.randn(m, 3, generator=gen, dtype=obstacles.points.dtype, device=obstacles.points.device)
        noise[:, 2] = 0.0
        obstacles.move_to(obstacles.points + math.sqrt(2 * c.diffusion * ctx.dt) * noise)
        split = torch.rand(m, generator=gen, dtype=obstacles.points.dtype) < 1 - math.exp(-c.split_rate * ctx.dt)
        room = c.max_obstacles - m
        chosen = torch.nonzero(split).flatten()[: max(room, 0)]
        if len(chosen) == 0:
            return []
        start = int(obstacles.ids.max()) + 1
        obstacles.append(obstacles.points[chosen] + torch.tensor([5.0, 0.0, 0.0], dtype=obstacles.points.dtype),
                         obstacles.tethered[chosen], f_max=obstacles.f_max[chosen])
        self.splits += len(chosen)
        return [Event("split", {"parent": int(obstacles.ids[i]), "child": start + k}) for k, i in enumerate(chosen)]


@register_effect
class WanderEffect(Effect):
    name = "wander"
    Config = WanderConfig
    local = True  # the load is a per-point density of r and the area element

    def build(self, context):
        return {"load": UniformLoad(self.config.rho)}

    def processes(self):
        return [WanderAndSplit(self.config)]

    def force_scale(self, grid) -> float:
        return self.config.rho * grid.L1 * grid.L2

    def record(self, problem, events):
        return {"splits": sum(e.kind == "split" for e in events)}

    def scalars(self, record):
        return {"wander/splits": record["splits"]}


# ---------------------------------------------------------------------- the tests
def plugin_scene(tmp_path: Path, **wander) -> Path:
    """The minimal scene, small, with the plugin's effect switched on."""
    from test_resume import small_scene_toml

    path = small_scene_toml(tmp_path, t_end=1.0)
    table = {"rho": 1e-6, **wander}
    body = "\n".join(f"{k} = {v}" for k, v in table.items())
    path.write_text(f'plugins = ["{HERE}"]\n' + path.read_text() + f"\n[effects.wander]\n{body}\n")
    return path


def test_the_load_has_an_autograd_gradient_and_the_integral_it_claims():
    mem = perturbed_membrane(5, 5, amplitude=3.0, seed=4, q=2)
    term = UniformLoad(2e-3)
    assert gradcheck_energy(mem, lambda m: term(m()))
    flat = perturbed_membrane(5, 5, amplitude=0.0, q=2)
    with torch.no_grad():
        flat.control_points[..., 2] += 7.0  # z = 7 nm everywhere: E = rho 7 A
        assert float(term(flat())) == pytest.approx(2e-3 * 7.0 * 100.0 * 100.0, rel=1e-12)


def test_a_registered_effect_and_process_run_through_the_command_line(tmp_path):
    from test_resume import _run

    from torchmembrane.io.render import read_records

    out = tmp_path / "run"
    done = _run(plugin_scene(tmp_path), out)
    assert done.returncode == 0, done.stderr
    records = read_records(out)
    counts = [len(r["obstacle_positions"]) for r in records]
    assert counts[0] == 1 and counts[-1] > 1 and counts == sorted(counts)  # the obstacles split as the run went
    splits = [e for r in records for e in r["events"] if e["kind"] == "split"]
    assert len(splits) == counts[-1] - 1 == sum(r["splits"] for r in records)
    assert all("load" in r["parts"] for r in records) and all(r["converged"] for r in records)
    final = torch.load(out / "final_state.pt")
    assert int(final["state"]["processes"]["wander"]["splits"]) == len(splits)
    assert final["state"]["obstacles"]["ids"].tolist() == list(range(counts[-1]))


@pytest.mark.slow
def test_the_plugin_run_killed_and_resumed_repeats_the_uninterrupted_run_bitwise(tmp_path):
    from test_resume import kill_and_resume

    kill_and_resume(plugin_scene(tmp_path), tmp_path / "A", tmp_path / "B", seed=7)


@pytest.mark.parametrize("line, field, reason", [
    ("rho = -1.0", "effects.wander.rho", "must be > 0, got -1"),
    ("max_obstacles = 2.5", "effects.wander.max_obstacles", "must be an integer, got float 2.5"),
    ("split_rat = 3.0", "effects.wander.split_rat", "unknown key; did you mean 'split_rate'?"),
])
def test_a_registered_effect_with_an_invalid_config_exits_2_naming_field_file_and_line(tmp_path, line, field, reason):
    from test_resume import _run

    scene = plugin_scene(tmp_path)
    text = scene.read_text().replace("rho = 1e-06", line if line.startswith("rho") else f"rho = 1e-6\n{line}")
    scene.write_text(text)
    number = next(i for i, row in enumerate(text.splitlines(), 1) if row == line)
    out = tmp_path / "out"
    done = _run(scene, out)
    assert done.returncode == 2, done.stderr
    assert f"{scene}:{number}: {field}: {reason}" in done.stderr
    assert not out.exists()


def test_an_unknown_effect_or_plugin_exits_2_and_writes_nothing(tmp_path):
    from test_resume import _run

    scene = plugin_scene(tmp_path)
    text = scene.read_text()
    scene.write_text(text.replace("[effects.wander]", "[effects.wandr]"))
    done = _run(scene, tmp_path / "out")
    assert done.returncode == 2
    assert "effects.wandr: unknown key; did you mean 'wander'?" in done.stderr
    scene.write_text(text.replace(str(HERE), str(HERE.with_name("no_such_plugin.py"))))
    done = _run(scene, tmp_path / "out")
    assert done.returncode == 2
    assert f"{scene}:1: plugins[0]: could not import" in done.stderr and "no such file" in done.stderr
    assert not (tmp_path / "out").exists()


def test_the_readme_example_effect_registers_and_builds():
    """The code block of the README's "Adding an effect" runs as printed and makes a working effect."""
    import re

    import torchmembrane as tm

    readme = (HERE.parents[1] / "README.md").read_text()
    section = readme[readme.index("## Adding an effect"):]
    (code,) = re.findall(r"```python\n(.*?)```", section[: section.index("\n## ", 10)], flags=re.S)[:1]
    exec(compile(code, "README.md", "exec", dont_inherit=True), {})  # not under this file's __future__ import
    mem = tm.Membrane(5, 5, 100.0, 100.0, q=2)
    with torch.no_grad():
        mem.control_points[..., 2] += 3.0
    problem = tm.QuasistaticProblem.of(mem, {"bending": {"mu_bend": 82.0}, "load": {"rho": 0.01}})
    total, parts = problem()
    assert float(parts["load"].detach()) == pytest.approx(0.01 * 3.0 * 100.0 * 100.0, rel=1e-12)
    assert problem.hessian().matrix.shape == (3 * mem.grid.num_control,) * 2  # its blocks are the local ones
