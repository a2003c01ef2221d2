"""The train-style experiment script runs and the obstacle carries the pressure load."""
import re
import subprocess
import sys
from pathlib import Path

import trimesh

ROOT = Path(__file__).resolve().parents[1]


def test_minimal_push_script(tmp_path):
    text = (ROOT / "experiments" / "scenes" / "minimal.toml").read_text()
    text = text.replace("n1 = 17", "n1 = 9").replace("n2 = 17", "n2 = 9").replace("q = 4 ", "q = 2 ")
    text = text.replace("t_end = 1.0", "t_end = 0.2")
    scene = tmp_path / "small.toml"
    scene.write_text(text)
    out = subprocess.run([sys.executable, str(ROOT / "experiments" / "minimal_push.py"), "--out", str(tmp_path / "run"),
                          "--scene", str(scene)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    match = re.search(r"obstacle force ([\d.]+) pN; pressure ([\d.]+) pN; friction ([-+\d.]+) pN; "
                      r"sum of all z forces ([-+\d.e]+) pN", out.stdout)
    force, pressure, friction, total = map(float, match.groups())
    # equilibrium: the z forces of all terms cancel to the solver's tolerance (1e-4 of 1.6 pN per coordinate)
    assert abs(total) < 1e-2 * pressure
    # the obstacle carries the pressure less the friction's share, which stays below 10 %
    assert abs(force - (pressure - friction)) < 1e-2 * pressure  # friction pulls down (< 0) while the sheet rises
    assert abs(friction) < 0.1 * pressure
    mesh = trimesh.load(tmp_path / "run" / "final.ply", process=False)
    assert len(mesh.faces) > 0
    assert list((tmp_path / "run" / "tensorboard").glob("events.out.tfevents.*"))
    assert list((tmp_path / "run" / "checkpoints").glob("checkpoint_*.pt"))
