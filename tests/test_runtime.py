"""torchmembrane.runtime.keep_freed_memory: freed tensors' memory is reused, and nothing computed changes.

Each measurement runs in a fresh process, since the setting is process-wide and cannot be undone.
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

from torchmembrane import runtime

glibc = pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                           reason="the setting is glibc's")

# 40 tensors of 2 MiB, written and freed, five times: the page faults after a first round
CHURN = """
import json, resource, torch
from torchmembrane.runtime import keep_freed_memory
applied = keep_freed_memory()
def churn():
    blocks = [torch.ones(1 << 18, dtype=torch.float64) for _ in range(40)]
    del blocks
churn()
start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    churn()
print(json.dumps({"applied": applied, "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start}))
"""

# an energy and its gradient on the section 4 grid, as hex floats
ENERGY = """
import json, torch
import torchmembrane as tm
from torchmembrane.runtime import keep_freed_memory
applied = keep_freed_memory()
sheet = tm.surfaces.SinusoidalSheet()
energy = tm.energies.EnergySum(bending=tm.energies.Bending(82.0), area=tm.energies.AreaGlobal(1e-3, sheet.area))
mem = tm.Membrane.fit(sheet.fn, 17, 25, sheet.L1, sheet.L2, q=4)
for _ in range(3):  # the later evaluations run on reused memory
    mem.zero_grad(set_to_none=True)
    total, _ = energy(mem())
    total.backward()
print(json.dumps({"applied": applied, "energy": float(total).hex(),
                  "grad": [float(v).hex() for v in mem.control_points.grad.reshape(-1)]}))
"""


def _child(code: str, malloc: str) -> dict:
    env = {**os.environ, runtime.ENV: malloc}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@glibc
def test_freed_tensors_are_reused_without_new_page_faults():
    kept, system = _child(CHURN, "kept"), _child(CHURN, "system")
    assert kept["applied"] and not system["applied"]
    # glibc's defaults map and unmap (or trim) the blocks, so every round touches fresh pages: the check
    # below fails without the setting, which this control shows
    assert system["faults"] > 2000
    assert kept["faults"] < 0.1 * system["faults"]


@glibc
def test_the_energy_and_gradient_are_bitwise_the_same_either_way():
    kept, system = _child(ENERGY, "kept"), _child(ENERGY, "system")
    assert kept["applied"] and not system["applied"]
    assert kept["energy"] == system["energy"]
    assert kept["grad"] == system["grad"]


def test_system_in_the_environment_leaves_malloc_alone(monkeypatch):
    monkeypatch.setenv(runtime.ENV, "system")
    monkeypatch.setattr(runtime, "_glibc", lambda: pytest.fail("the C library was touched"))
    assert runtime.keep_freed_memory() is False


def test_another_c_library_is_left_alone(monkeypatch):
    monkeypatch.delenv(runtime.ENV, raising=False)
    monkeypatch.setattr(platform, "libc_ver", lambda *a, **k: ("", ""))
    assert runtime._glibc() is None
    assert runtime.keep_freed_memory() is False


def test_a_bad_setting_names_the_variable(monkeypatch):
    monkeypatch.setenv(runtime.ENV, "jemalloc")
    with pytest.raises(ValueError, match="TORCHMEMBRANE_MALLOC must be 'kept' or 'system'.*'jemalloc'"):
        runtime.keep_freed_memory()
