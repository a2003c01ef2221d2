"""A run folder is one run, and the command line says plainly what happened (exit codes, streams, errors).

Most cases call ``torchmembrane.cli.main`` in this process (the real parser, runner and writers,
without paying the interpreter start per case); the signal cases run the console script.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchmembrane.cli import main
from torchmembrane.io.records import read_records

from test_resume import CLI, small_scene_toml


def run_cli(capsys, *args) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def scene_in(folder: Path, **overrides) -> Path:
    """The minimal scene on 9 x 9, q = 2, without figures (faster), written into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    return small_scene_toml(folder, **{"t_end": 0.2, "figures": "false", **overrides})


@pytest.fixture
def scene(tmp_path) -> Path:
    return scene_in(tmp_path / "scene")


# ---------------------------------------------------------------------- one run per folder
def test_a_folder_that_holds_a_run_is_refused_unless_overwrite(tmp_path, capsys, scene):
    out = tmp_path / "run"
    code, stdout, _ = run_cli(capsys, "run", scene, "--out", out, "--no-progress")
    assert code == 0 and json.loads(stdout)["steps"] == 3
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    other = scene_in(tmp_path / "other", t_end=0.3)
    code, stdout, err = run_cli(capsys, "run", other, "--out", out, "--no-progress")
    assert code == 2 and stdout == ""
    assert f"error: {out} already holds a run; continue it with --resume, replace it with --overwrite" in err
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before  # nothing touched
    code, stdout, _ = run_cli(capsys, "run", other, "--out", out, "--no-progress", "--overwrite")
    assert code == 0 and json.loads(stdout)["steps"] == 4
    assert [r["step"] for r in read_records(out)] == [0, 1, 2, 3]  # one run's records, not two
    assert len(list((out / "tensorboard").glob("events.*"))) == 1


def test_overwrite_never_clears_a_folder_that_is_not_a_run(tmp_path, capsys, scene):
    out = tmp_path / "notes"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    code, _, err = run_cli(capsys, "run", scene, "--out", out, "--overwrite", "--no-progress")
    assert code == 2 and "holds files that are not a torchmembrane run" in err
    assert (out / "thesis.tex").read_text() == "precious"


def test_resume_refuses_the_checkpoint_of_another_scene_and_says_what_differs(tmp_path, capsys, scene):
    out = tmp_path / "run"
    assert run_cli(capsys, "run", scene, "--out", out, "--no-progress")[0] == 0
    changed = scene_in(tmp_path / "changed", t_end=0.3, mu_bend=60.0)
    code, _, err = run_cli(capsys, "run", changed, "--out", out, "--resume", "--no-progress")
    assert code == 2 and "the checkpoint in" in err and "belongs to another scene" in err
    assert "effects.bending.mu_bend: 82.0 -> 60.0" in err and "time.t_end: 0.2 -> 0.3" in err
    assert json.loads((out / "scene.json").read_text())["effects"]["bending"]["mu_bend"] == 82.0  # not rewritten
    code, _, err = run_cli(capsys, "run", scene, "--out", tmp_path / "empty", "--resume", "--no-progress")
    assert code == 2 and "holds no valid checkpoint to resume from" in err
    assert not (tmp_path / "empty").exists()


# ---------------------------------------------------------------------- exit codes and streams
@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_checkpoints_exits_128_plus_it_and_says_how_to_resume(tmp_path, signum, code):
    scene = scene_in(tmp_path, t_end=2.0)
    out = tmp_path / "run"
    proc = subprocess.Popen([*CLI, "run", str(scene), "--out", str(out), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not list((out / "checkpoints").glob("checkpoint_*.pt.sha256")):
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    os.kill(proc.pid, signum)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == code, stderr
    status = json.loads(stdout)
    assert status["stopped"] is True and status["signal"] == signal.Signals(signum).name
    assert f"continue with: torchmembrane run {scene} --out {out} --resume" in stderr
    done = subprocess.run([*CLI, "run", str(scene), "--out", str(out), "--no-progress", "--resume"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["steps"] == 21


def test_unconverged_steps_exit_3_and_are_named_and_stdout_stays_json(tmp_path, capsys):
    scene = scene_in(tmp_path, max_outer=1, max_iter=2)
    code, stdout, err = run_cli(capsys, "run", scene, "--out", tmp_path / "run", "--no-progress")
    summary = json.loads(stdout)  # only the summary on stdout
    assert code == 3 and summary["unconverged_steps"] == [0, 1, 2]
    assert "error: 3 of 3 steps did not converge: steps [0, 1, 2]" in err
    assert "step 1 (t = 0.100 s) did not converge" in err


def test_obstacles_outside_the_sheet_or_unused_are_warned_about(tmp_path, capsys):
    text = scene_in(tmp_path, t_end=0.1).read_text()
    far = tmp_path / "far.toml"
    far.write_text(text.replace("position = [200.0, 200.0, -5.0]", "position = [200.0, 1000.0, -5.0]"))
    with pytest.warns(UserWarning, match=r"obstacles\[0\]: y = 1000 nm lies outside the sheet's extent in y "
                                         r"\[0, 400\] nm \(x wraps with the period, y does not\)"):
        main(["describe", str(far)])
    unused = tmp_path / "unused.toml"
    unused.write_text(text.replace("[effects.push]\nmu_push = 1e3", ""))
    with pytest.warns(UserWarning, match="1 obstacle\\(s\\) but no effect reads them"):
        main(["describe", str(unused)])
    capsys.readouterr()


# ---------------------------------------------------------------------- one-line errors
def test_unreadable_scenes_and_bad_devices_are_one_line_errors(tmp_path, capsys, scene):
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe name")
    cases = [
        ((tmp_path / "missing.toml",), f"error: {tmp_path / 'missing.toml'}: cannot read the scene file: No such file"),
        ((tmp_path,), f"error: {tmp_path}: cannot read the scene file: Is a directory"),
        ((binary,), f"error: {binary}: is not a UTF-8 text file"),
        ((scene, "--device", "foo"), "error: --device 'foo' is not a torch device"),
    ]
    if not torch.cuda.is_available():
        cases.append(((scene, "--device", "cuda"), "error: --device cuda: CUDA is not available here"))
    for args, message in cases:
        code, stdout, err = run_cli(capsys, "run", *args, "--out", tmp_path / "out", "--no-progress")
        assert code == 2 and stdout == "" and err.startswith(message), err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_build_time_scene_errors_name_the_effect_the_file_and_the_line(tmp_path, capsys):
    text = scene_in(tmp_path, t_end=0.1).read_text()
    lonely = tmp_path / "lonely.toml"
    start = text.index("[[obstacles]]")
    lonely.write_text(text[:start] + text[text.index("[time]"):])  # push without obstacles
    code, _, err = run_cli(capsys, "run", lonely, "--out", tmp_path / "out", "--no-progress")
    line = next(i for i, row in enumerate(lonely.read_text().splitlines(), 1) if row == "[effects.push]")
    assert code == 2 and err.startswith(f"error: {lonely}:{line}: effects.push: reads the obstacles' distances")
    empty = tmp_path / "empty.toml"
    head = text[:text.index("[effects.")]
    empty.write_text(head + text[text.index("[[obstacles]]"):])
    code, _, err = run_cli(capsys, "run", empty, "--out", tmp_path / "out", "--no-progress")
    assert code == 2 and f"error: {empty}: effects: switches on no energy term" in err
    assert not (tmp_path / "out").exists()


def test_an_unwritable_out_and_a_folder_that_is_not_a_run_are_one_line_errors(tmp_path, capsys, scene):
    blocker = tmp_path / "file"
    blocker.write_text("")
    code, stdout, err = run_cli(capsys, "run", scene, "--out", blocker / "run", "--no-progress")
    assert code == 1 and stdout == "" and err.startswith(f"error: {blocker / 'run'}: ") and "Traceback" not in err
    assert "--resume" not in err  # nothing was checkpointed, so there is nothing to resume
    for command in ("render", "export"):
        code, _, err = run_cli(capsys, command, tmp_path)
        assert code == 2 and err.startswith(f"error: {tmp_path} is not a run folder"), err


# ---------------------------------------------------------------------- options that do something
def test_figures_false_writes_no_figures(tmp_path, capsys, scene):
    out = tmp_path / "run"
    assert run_cli(capsys, "run", scene, "--out", out, "--no-progress")[0] == 0
    assert not (out / "figures").exists() and (out / "summary.json").exists()
    on = scene_in(tmp_path / "on", figures="true")
    assert run_cli(capsys, "run", on, "--out", tmp_path / "with", "--no-progress")[0] == 0
    assert (tmp_path / "with" / "figures" / "energies.png").exists()


def test_version_and_python_dash_m(capsys):
    from torchmembrane import __version__

    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0 and capsys.readouterr().out.strip() == f"torchmembrane {__version__}"
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    assert "the scene file (TOML, see docs/scenes.md)" in capsys.readouterr().out
    done = subprocess.run([sys.executable, "-m", "torchmembrane", "--version"], capture_output=True, text=True,
                          timeout=120)
    assert done.stdout.strip() == f"torchmembrane {__version__}"
