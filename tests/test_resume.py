"""Kill-and-resume: a run killed with SIGKILL and resumed repeats an uninterrupted run bitwise (CPU, float64)."""
from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchmembrane.io.checkpoint import checkpoint_path, list_checkpoints, load_latest_checkpoint, save_checkpoint
from torchmembrane.io.render import read_records

ROOT = Path(__file__).resolve().parents[1]
_SCRIPT = Path(sys.executable).with_name("torchmembrane")  # the console script of this environment
CLI = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "torchmembrane.cli"]


def small_scene_toml(tmp_path: Path, **overrides) -> Path:
    """The shipped minimal scene with a coarse grid and a short time span, written to tmp_path."""
    text = (ROOT / "experiments" / "scenes" / "minimal.toml").read_text()
    values = {"n1": 9, "n2": 9, "q": 2, "t_end": 0.5, "checkpoint_every": 1, **overrides}
    for key, value in values.items():
        text, count = re.subn(rf"^{key} = [^\n#]*", f"{key} = {value}", text, flags=re.M)
        assert count == 1, key
    path = tmp_path / "scene.toml"
    path.write_text(text)
    return path


def _run(scene: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, "run", str(scene), "--out", str(out), "--no-progress", *extra],
                          capture_output=True, text=True, timeout=600)


def _committed(folder: Path) -> list[tuple[int, Path]]:
    """(step, checksum file) of the committed checkpoints of a run folder (older ones are pruned as it goes)."""
    found = list_checkpoints(folder / "checkpoints")
    return [(step, checksum) for step, path in found if (checksum := path.with_name(path.name + ".sha256")).exists()]


def _newest_committed_step(folder: Path) -> int:
    """The step of the newest committed checkpoint of a run folder, 0 if none."""
    return max((step for step, _ in _committed(folder)), default=0)


def assert_same(a, b, where: str = "") -> None:
    """Nested dicts, lists and tensors equal bitwise (dtype and shape included; NaN equals NaN)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            assert_same(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):  # bitwise, NaN (an obstacle with the scene-wide F_max) equal to NaN
        assert a.dtype == b.dtype and a.shape == b.shape, where
        torch.testing.assert_close(a, b, rtol=0.0, atol=0.0, equal_nan=True, msg=where)
    else:
        assert a == b, where


def kill_and_resume(scene: Path, a: Path, b: Path, seed: int = 20261216, done_codes=(0,)) -> None:
    """Run ``scene`` into ``a``; run it into ``b``, SIGKILL it mid-run, resume it; assert both folders agree bitwise.

    The kill comes after a seeded step k at a seeded moment within the next step: mid-step, mid-write
    or between the two renames.  k leaves at least two steps to go, so the kill lands before the run ends.
    ``done_codes``: the exit codes of a finished run (3 too for a scene whose steps may not all converge).
    """
    done = _run(scene, a)
    assert done.returncode in done_codes, done.stderr
    n_steps = len(read_records(a))
    # the wall time of one step, from the commit times of the checkpoints run A kept
    stamps = sorted(checksum.stat().st_mtime for _, checksum in _committed(a))
    step_time = min(later - earlier for earlier, later in zip(stamps, stamps[1:]))
    rng = random.Random(seed)
    k = rng.randint(1, n_steps - 3)
    delay = rng.uniform(0.0, step_time)
    proc = subprocess.Popen([*CLI, "run", str(scene), "--out", str(b), "--no-progress"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        while _newest_committed_step(b) < k:
            assert proc.poll() is None, f"the run ended before it committed checkpoint {k}"
            assert time.monotonic() < deadline, f"no checkpoint {k} within 300 s"
            time.sleep(0.01)
        time.sleep(delay)
        assert proc.poll() is None, "the run finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert _newest_committed_step(b) < n_steps, f"killed at step {k} + {delay:.2f} s, after the last step"
    assert not (b / "final_state.pt").exists()

    resumed = _run(scene, b, "--resume")
    assert resumed.returncode == done.returncode, resumed.stderr
    # the whole simulation state: control points, obstacles (any number), processes, generator, step, time
    assert_same(torch.load(a / "final_state.pt"), torch.load(b / "final_state.pt"), "final_state")
    assert_same(torch.load(a / "trajectory.pt"), torch.load(b / "trajectory.pt"), "trajectory")

    def strip(records):
        return [{k: v for k, v in r.items() if k != "wall_time"} for r in records]

    # every field of every step record, the area ratios against the initial shape included
    assert strip(read_records(a)) == strip(read_records(b))
    lines = [json.loads(line)["step"] for line in (b / "records.jsonl").read_text().splitlines()]
    assert lines == sorted(set(lines)), "records.jsonl keeps no duplicated steps after the resume"


@pytest.mark.slow
def test_sigkill_then_resume_repeats_the_uninterrupted_run_bitwise(tmp_path):
    kill_and_resume(small_scene_toml(tmp_path, t_end=1.0), tmp_path / "A", tmp_path / "B")


def test_truncated_newest_checkpoint_warns_and_falls_back(tmp_path):
    folder = tmp_path / "checkpoints"
    for step in (1, 2, 3):
        save_checkpoint(folder, step, {"step": step, "x": torch.full((4,), float(step), dtype=torch.float64)})
    newest = checkpoint_path(folder, 3)
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 2])  # a torn write
    with pytest.warns(RuntimeWarning, match=r"checkpoint_000003\.pt is invalid .*truncated or corrupt"):
        step, payload = load_latest_checkpoint(folder)
    assert step == 2
    assert torch.equal(payload["x"], torch.full((4,), 2.0, dtype=torch.float64))


def test_uncommitted_newest_checkpoint_warns_and_falls_back(tmp_path):
    folder = tmp_path / "checkpoints"
    for step in (4, 5):
        save_checkpoint(folder, step, {"step": step})
    (folder / "checkpoint_000005.pt.sha256").unlink()  # killed between the data rename and the checksum rename
    with pytest.warns(RuntimeWarning, match="missing"):
        step, payload = load_latest_checkpoint(folder)
    assert (step, payload) == (4, {"step": 4})
