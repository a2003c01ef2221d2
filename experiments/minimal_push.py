"""One obstacle pushing a pressed sheet, written as a train-style loop over the public API.

    python experiments/minimal_push.py --out runs/minimal_push [--scene experiments/scenes/minimal.toml]

The same run as ``torchmembrane run`` but spelled out: build the scene, loop over the
quasistatic steps, log each step with a SummaryWriter, checkpoint every few steps,
export a mesh at the end.  Prints the force balance in z the minimal scene is built
for: the obstacle carries the pressure on the sheet, less what the held edges take (the
frame's reaction) and the share that the tangential friction (the solver's per-step
in-plane drag) takes while the sheet moves.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from torchmembrane.io.checkpoint import save_checkpoint
from torchmembrane.simulation.build import build
from torchmembrane.simulation.loop import Simulation
from torchmembrane.simulation.scene import load_scene

ROOT = Path(__file__).resolve().parent


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--scene", type=Path, default=ROOT / "scenes" / "minimal.toml")
    args = parser.parse_args(argv)
    scene = load_scene(args.scene)
    run = build(scene)
    args.out.mkdir(parents=True, exist_ok=True)
    writer = SummaryWriter(str(args.out / "tensorboard"))
    sim = Simulation(run)  # t_end, dt and the solver config from the scene
    for record in tqdm(sim, total=round(scene.time.t_end / scene.time.dt) + 1, desc=scene.name):
        for name, value in record.parts.items():
            writer.add_scalar(f"energy/{name}", value, record.step)
        writer.add_scalar("solver/iterations", record.iterations, record.step)
        writer.add_scalar("force/obstacle", record.obstacle_forces[0], record.step)
        if record.step % scene.output.checkpoint_every == 0:
            save_checkpoint(args.out / "checkpoints", record.step, {"state": sim.state().to_dict()})
        if not record.converged:
            tqdm.write(f"step {record.step}: {record.reason}")
    writer.close()
    run.membrane.to_trimesh().export(args.out / "final.ply")
    # force balance in z: a uniform z translation of all control points translates the sheet,
    # so sum_j dE_term/dX_j,z is the z force a term exerts; they sum to zero at equilibrium
    problem = run.problem
    inputs = problem.inputs(run.membrane(second_order=problem.second_order))
    forces = {}
    for name, term in problem.energy.terms.items():
        (grad,) = torch.autograd.grad(term(inputs), run.membrane.control_points, retain_graph=True, allow_unused=True)
        forces[name] = 0.0 if grad is None else -float(grad[..., 2].sum())
    print("z forces on the sheet (pN): " + ", ".join(f"{k} {v:+.4f}" for k, v in forces.items()))
    print(f"obstacle force {record.obstacle_forces[0]:.4f} pN; pressure {-forces.get('volume', 0.0):.4f} pN; "
          f"edges {forces.get('edges', 0.0):+.4f} pN; friction {forces.get('friction', 0.0):+.4f} pN; "
          f"sum of all z forces {sum(forces.values()):+.2e} pN")

if __name__ == "__main__":
    main()
