"""Checkpoints that lose nothing: atomic writes, a checksum, the last K kept.

Layout of a run folder's checkpoints::

    checkpoint_000010.pt         torch.save(payload), loadable with torch.load
    checkpoint_000010.pt.sha256  "<hex digest>  checkpoint_000010.pt" (sha256sum format)

Both files are written to a temporary file in the same directory, flushed, fsynced
and renamed over the final name (``os.replace``), data first, checksum second, and
the directory is fsynced after each rename.  The checksum is the commit mark: a
checkpoint whose ``.sha256`` is missing (a crash between the two renames) or does
not match the data (a truncated or corrupted file) is invalid, and
:func:`load_latest_checkpoint` warns and falls back to the previous one.  A crash
while writing leaves only a temporary file (``.checkpoint_*.tmp``), which the next
save removes.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import secrets
import warnings
from pathlib import Path

import torch

_NAME = re.compile(r"^checkpoint_(\d+)\.pt$")
_TEMP_PREFIX = ".checkpoint_"
_TEMP_SUFFIX = ".tmp"


def _fsync_directory(directory: Path) -> None:
    """Make a rename in ``directory`` durable (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _create_temporary(directory: Path, prefix: str) -> tuple[int, str]:
    """Open a new file ``directory/prefix<random>.tmp`` exclusively; (descriptor, path).

    Unlike ``tempfile.mkstemp`` (always 0600) the file is created with mode 0666, so
    the umask gives it the same permissions as any other file the run writes.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0) | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        temp = os.path.join(directory, f"{prefix}{secrets.token_hex(8)}{_TEMP_SUFFIX}")
        try:
            return os.open(temp, flags, 0o666), temp
        except FileExistsError:
            continue
    raise FileExistsError(f"could not create a temporary file {prefix}*{_TEMP_SUFFIX} in {directory}")


def write_bytes_atomic(path: Path, data: bytes, temp_prefix: str) -> None:
    """Write ``data`` to ``path`` via a fsynced temporary file in the same directory and a rename.

    The file gets the usual permissions (0666 less the umask, e.g. 0644), like files
    written with ``open()``.
    """
    path = Path(path)
    fd, temp = _create_temporary(path.parent, temp_prefix)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(temp)
        raise
    _fsync_directory(path.parent)


def write_json_atomic(path: str | Path, obj, *, indent: int = 2) -> Path:
    """Write ``obj`` as strict JSON (NaN and infinity refused) atomically to ``path``.

    Tensors and numpy values are written through ``tolist()``, paths as strings.
    Returns the path.
    """
    path = Path(path)

    def default(value):
        if hasattr(value, "tolist"):
            return value.tolist()
        if isinstance(value, Path):
            return str(value)
        raise TypeError(f"{type(value).__name__} is not JSON serializable")

    text = json.dumps(obj, indent=indent, allow_nan=False, default=default) + "\n"
    write_bytes_atomic(path, text.encode("utf-8"), f".{path.name}.")
    return path


def checkpoint_path(directory: str | Path, step: int) -> Path:
    """``directory / checkpoint_{step:06d}.pt``."""
    return Path(directory) / f"checkpoint_{step:06d}.pt"


def _checksum_path(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def list_checkpoints(directory: str | Path) -> list[tuple[int, Path]]:
    """(step, path) of the checkpoint files in ``directory``, oldest first (valid or not)."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = []
    for entry in directory.iterdir():
        match = _NAME.match(entry.name)
        if match and entry.is_file():
            found.append((int(match.group(1)), entry))
    return sorted(found)


def save_checkpoint(directory: str | Path, step: int, payload: dict, *, keep: int | None = 3) -> Path:
    """Write ``payload`` atomically as ``checkpoint_{step:06d}.pt`` with its checksum.

    Args:
        directory: the run folder (created if missing).
        step: the step counter (an integer >= 0); an existing checkpoint of the same
            step is replaced.
        payload: a dict of what the run needs to resume (state dicts, buffers, tensors,
            numbers); with the default ``torch.load(weights_only=True)`` it must hold
            only tensors and plain Python containers and scalars.
        keep: how many of the newest checkpoints to keep (>= 1); None keeps all.

    Returns:
        The path of the checkpoint.
    """
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise ValueError(f"step must be an integer >= 0, got {step!r}")
    if not isinstance(payload, dict):
        raise TypeError(f"payload must be a dict, got {type(payload).__name__}")
    if keep is not None and (isinstance(keep, bool) or not isinstance(keep, int) or keep < 1):
        raise ValueError(f"keep must be an integer >= 1 or None, got {keep!r}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    for stale in directory.glob(f"{_TEMP_PREFIX}*{_TEMP_SUFFIX}"):
        with contextlib.suppress(OSError):
            stale.unlink()
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    data = buffer.getvalue()
    digest = hashlib.sha256(data).hexdigest()
    path = checkpoint_path(directory, step)
    checksum = _checksum_path(path)
    # replacing a step: uncommit it first, so a crash in between leaves it invalid, not mismatched
    with contextlib.suppress(OSError):
        checksum.unlink()
    write_bytes_atomic(path, data, _TEMP_PREFIX)
    write_bytes_atomic(checksum, f"{digest}  {path.name}\n".encode("ascii"), _TEMP_PREFIX)
    if keep is not None:
        for _, old in list_checkpoints(directory)[:-keep]:
            for victim in (_checksum_path(old), old):
                with contextlib.suppress(OSError):
                    victim.unlink()
    return path


def _read_verified(path: Path) -> bytes:
    """The bytes of a checkpoint whose checksum matches, else ValueError saying why."""
    checksum = _checksum_path(path)
    if not checksum.is_file():
        raise ValueError(f"{checksum.name} is missing (the write did not complete)")
    expected = checksum.read_text(encoding="ascii", errors="replace").split()
    if not expected or not re.fullmatch(r"[0-9a-f]{64}", expected[0]):
        raise ValueError(f"{checksum.name} does not hold a sha256 digest")
    data = path.read_bytes()
    actual = hashlib.sha256(data).hexdigest()
    if actual != expected[0]:
        raise ValueError(f"sha256 mismatch ({len(data)} bytes; truncated or corrupt)")
    return data


def load_latest_checkpoint(
    directory: str | Path, *, map_location=None, weights_only: bool = True
) -> tuple[int, dict] | None:
    """(step, payload) of the newest valid checkpoint in ``directory``, or None if there is none.

    A newest checkpoint that is truncated, corrupt, unreadable or without its checksum
    gives a warning (``RuntimeWarning``) and the previous one is tried.  When files
    exist but none is valid, every one is warned about and None is returned.

    Args:
        directory: the run folder.
        map_location: passed to ``torch.load`` (e.g. the device to resume on).
        weights_only: passed to ``torch.load``; True restricts payloads to tensors and
            plain containers (the safe default).
    """
    found = list_checkpoints(directory)
    for step, path in reversed(found):
        try:
            data = _read_verified(path)
            payload = torch.load(io.BytesIO(data), map_location=map_location, weights_only=weights_only)
        except Exception as err:  # noqa: BLE001 - any failure means: use the previous one
            warnings.warn(f"checkpoint {path} is invalid ({err}); falling back to the previous one",
                          RuntimeWarning, stacklevel=2)
            continue
        if not isinstance(payload, dict):
            warnings.warn(f"checkpoint {path} does not hold a dict; falling back to the previous one",
                          RuntimeWarning, stacklevel=2)
            continue
        return step, payload
    if found:
        warnings.warn(f"no valid checkpoint among the {len(found)} in {directory}", RuntimeWarning, stacklevel=2)
    return None
