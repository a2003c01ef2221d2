"""Start-up cost: a run imports neither torch._dynamo nor matplotlib until it draws (issue 16)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PROBE = """
import sys, copy, tomllib
import torchmembrane as tm
data = tomllib.loads(open(sys.argv[1]).read())
data["membrane"].update(n1=9, n2=9, q=2)
data["time"]["t_end"] = 0.1
sim = tm.Simulation(tm.build(tm.Scene.from_dict(data)))
sim.step()
sim.step()
print(int("torch._dynamo" in sys.modules), int("matplotlib" in sys.modules))
"""


def test_a_run_imports_neither_dynamo_nor_matplotlib():
    out = subprocess.run([sys.executable, "-c", PROBE, str(ROOT / "experiments" / "scenes" / "minimal.toml")],
                         capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.split() == ["0", "0"], out.stdout + out.stderr
