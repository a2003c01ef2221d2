"""Checkpoints: round trip, keep-last-K, detection of truncated and corrupt files, atomicity."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import pytest
import torch

from torchmembrane.io import checkpoint as ckpt
from torchmembrane.io.checkpoint import list_checkpoints, load_latest_checkpoint, save_checkpoint, write_json_atomic


def _payload(step: int) -> dict:
    gen = torch.Generator().manual_seed(step)
    return {
        "step": step,
        "control_points": torch.randn(16, 19, 3, generator=gen, dtype=torch.float64),
        "tethered": torch.tensor([True, False, step % 2 == 0]),
        "generator": gen.get_state(),
        "optimizer": {"state": {0: {"history": [torch.ones(3) * step]}}, "param_groups": [{"lr": 1.0}]},
    }


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], torch.Tensor):
            assert torch.equal(a[key], b[key]), key
    assert a["step"] == b["step"]
    assert torch.equal(a["optimizer"]["state"][0]["history"][0], b["optimizer"]["state"][0]["history"][0])


def _names(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


def test_round_trip_and_file_layout(tmp_path):
    path = save_checkpoint(tmp_path, 7, _payload(7))
    assert path == tmp_path / "checkpoint_000007.pt"
    assert _names(tmp_path) == ["checkpoint_000007.pt", "checkpoint_000007.pt.sha256"]
    # the data file is a plain torch.save file; the sidecar is in sha256sum format
    _same(torch.load(path, weights_only=True), _payload(7))
    digest, name = (tmp_path / "checkpoint_000007.pt.sha256").read_text().split()
    assert name == "checkpoint_000007.pt" and len(digest) == 64
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        step, payload = load_latest_checkpoint(tmp_path)
    assert step == 7
    _same(payload, _payload(7))


def test_none_when_there_are_no_checkpoints(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_latest_checkpoint(tmp_path) is None
        assert load_latest_checkpoint(tmp_path / "missing") is None


def test_keeps_the_last_k(tmp_path):
    for step in range(0, 60, 10):
        save_checkpoint(tmp_path, step, _payload(step), keep=3)
    assert [s for s, _ in list_checkpoints(tmp_path)] == [30, 40, 50]
    assert _names(tmp_path) == sorted(f"checkpoint_{s:06d}.pt{ext}" for s in (30, 40, 50) for ext in ("", ".sha256"))
    save_checkpoint(tmp_path, 60, _payload(60), keep=1)
    assert _names(tmp_path) == ["checkpoint_000060.pt", "checkpoint_000060.pt.sha256"]
    for step in range(3):
        save_checkpoint(tmp_path / "all", step, _payload(step), keep=None)
    assert [s for s, _ in list_checkpoints(tmp_path / "all")] == [0, 1, 2]


def test_steps_sort_numerically_past_six_digits(tmp_path):
    save_checkpoint(tmp_path, 999_999, _payload(1))
    save_checkpoint(tmp_path, 1_000_000, _payload(2))
    assert load_latest_checkpoint(tmp_path)[0] == 1_000_000


def test_truncated_newest_falls_back_to_the_previous_with_a_warning(tmp_path):
    save_checkpoint(tmp_path, 1, _payload(1))
    newest = save_checkpoint(tmp_path, 2, _payload(2))
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 2])
    with pytest.warns(RuntimeWarning, match=r"checkpoint_000002\.pt is invalid \(sha256 mismatch"):
        step, payload = load_latest_checkpoint(tmp_path)
    assert step == 1
    _same(payload, _payload(1))


def test_a_single_corrupt_byte_is_detected(tmp_path):
    save_checkpoint(tmp_path, 1, _payload(1))
    newest = save_checkpoint(tmp_path, 2, _payload(2))
    data = bytearray(newest.read_bytes())
    data[len(data) // 2] ^= 0x01
    newest.write_bytes(bytes(data))
    with pytest.warns(RuntimeWarning, match=r"checkpoint_000002\.pt is invalid \(sha256 mismatch"):
        assert load_latest_checkpoint(tmp_path)[0] == 1
    # with nothing to fall back to: a warning per file, then None
    (tmp_path / "checkpoint_000001.pt").write_bytes(b"")
    with pytest.warns(RuntimeWarning) as record:
        assert load_latest_checkpoint(tmp_path) is None
    messages = [str(w.message) for w in record]
    assert any("checkpoint_000002.pt is invalid" in m for m in messages)
    assert any("checkpoint_000001.pt is invalid" in m for m in messages)
    assert any("no valid checkpoint among the 2" in m for m in messages)


def test_a_checkpoint_without_its_checksum_is_not_committed(tmp_path):
    save_checkpoint(tmp_path, 1, _payload(1))
    save_checkpoint(tmp_path, 2, _payload(2))
    (tmp_path / "checkpoint_000002.pt.sha256").unlink()
    with pytest.warns(RuntimeWarning, match=r"checkpoint_000002\.pt\.sha256 is missing"):
        assert load_latest_checkpoint(tmp_path)[0] == 1


def test_a_failed_write_leaves_the_previous_checkpoint_and_no_debris(tmp_path, monkeypatch):
    save_checkpoint(tmp_path, 1, _payload(1))
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}

    def broken_fsync(fd):
        raise OSError("disk full")

    monkeypatch.setattr(ckpt.os, "fsync", broken_fsync)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(tmp_path, 2, _payload(2))
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    assert load_latest_checkpoint(tmp_path)[0] == 1


def test_stale_temporary_files_are_ignored_and_removed(tmp_path):
    save_checkpoint(tmp_path, 1, _payload(1))
    (tmp_path / ".checkpoint_abc.tmp").write_bytes(b"half a checkpoint")
    assert load_latest_checkpoint(tmp_path)[0] == 1
    save_checkpoint(tmp_path, 2, _payload(2))
    assert not list(tmp_path.glob(".checkpoint_*"))


def test_replacing_a_step(tmp_path):
    save_checkpoint(tmp_path, 3, _payload(3))
    save_checkpoint(tmp_path, 3, _payload(4))
    step, payload = load_latest_checkpoint(tmp_path)
    assert step == 3 and payload["step"] == 4


def test_bad_arguments(tmp_path):
    with pytest.raises(TypeError, match="payload must be a dict"):
        save_checkpoint(tmp_path, 1, [1, 2])
    with pytest.raises(ValueError, match="step must be an integer >= 0"):
        save_checkpoint(tmp_path, -1, {})
    with pytest.raises(ValueError, match="keep must be"):
        save_checkpoint(tmp_path, 1, {}, keep=0)
    assert list_checkpoints(tmp_path) == []


_WRITER = textwrap.dedent("""
    import sys, torch
    from torchmembrane.io.checkpoint import save_checkpoint
    out = sys.argv[1]
    step = 0
    while True:
        step += 1
        save_checkpoint(out, step, {"step": step, "data": torch.full((1 << 20,), float(step), dtype=torch.float64)})
""")


def test_sigkill_while_writing_never_leaves_an_invalid_newest(tmp_path):
    """A writer killed at a random moment: the newest committed checkpoint is whole."""
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(tmp_path)], stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while len(list_checkpoints(tmp_path)) < 2:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the writer made no checkpoints"
            time.sleep(0.01)
        time.sleep(0.05 + (os.getpid() % 7) * 0.013)  # somewhere inside a later write
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        step, payload = load_latest_checkpoint(tmp_path)
    assert payload["step"] == step
    assert torch.equal(payload["data"], torch.full((1 << 20,), float(step), dtype=torch.float64))
    newest = list_checkpoints(tmp_path)[-1][0]
    # the only thing a kill can leave uncommitted is the very newest file (killed between its two renames)
    assert step == newest or (step == newest - 1 and len(record) == 1)


def test_write_json_atomic(tmp_path):
    path = tmp_path / "summary.json"
    write_json_atomic(path, {"a": 1.5, "t": torch.tensor([1.0, 2.0]), "p": Path("x/y"), "n": None})
    assert json.loads(path.read_text()) == {"a": 1.5, "t": [1.0, 2.0], "p": "x/y", "n": None}
    with pytest.raises(ValueError, match="Out of range float"):
        write_json_atomic(path, {"bad": math.nan})
    with pytest.raises(TypeError, match="object is not JSON serializable"):
        write_json_atomic(path, {"bad": object()})
    # a failed write keeps the old file and leaves nothing behind
    assert json.loads(path.read_text())["a"] == 1.5
    assert _names(tmp_path) == ["summary.json"]


def test_a_cut_off_last_record_is_left_out_with_a_warning(tmp_path):
    from torchmembrane.io.records import read_records

    path = tmp_path / "records.jsonl"
    path.write_text('{"step": 0, "x": 1}\n{"step": 1, "x": 2}\n{"step": 1, "x": 3}\n{"step": 2, "x"')
    with pytest.warns(RuntimeWarning, match=r"records.jsonl:4: a cut-off record is left out"):
        records = read_records(tmp_path)
    assert records == [{"step": 0, "x": 1}, {"step": 1, "x": 3}]  # the last record of a step wins
    path.write_text('{"step": 0}\n{"step": \n{"step": 2}\n')
    with pytest.raises(ValueError, match=r"records.jsonl:2: not a JSON record"):
        read_records(tmp_path)


@pytest.mark.skipif(os.name != "posix", reason="POSIX permission bits")
@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_atomic_files_get_the_usual_permissions(tmp_path, umask):
    old = os.umask(umask)
    try:
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
        summary = write_json_atomic(tmp_path / "summary.json", {"ok": True})
        saved = save_checkpoint(tmp_path / "checkpoints", 3, _payload(3))
    finally:
        os.umask(old)
    expected = 0o666 & ~umask
    assert plain.stat().st_mode & 0o777 == expected
    for path in (summary, saved, saved.with_name(saved.name + ".sha256")):
        assert path.stat().st_mode & 0o777 == expected, path
    assert not list((tmp_path / "checkpoints").glob(".checkpoint_*"))
