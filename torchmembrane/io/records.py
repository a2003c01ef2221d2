"""The step records of a run folder: records.jsonl, one JSON object per line, appended as a run goes."""
from __future__ import annotations

import json
import warnings
from pathlib import Path


def read_records(folder: Path) -> list[dict]:
    """The step records of a run folder (records.jsonl), last record per step wins (resumed runs).

    A last line that does not parse (a write cut off by a crash or a full disk) is left out
    with a RuntimeWarning; a bad line before the last one raises ValueError naming it.
    """
    path = Path(folder) / "records.jsonl"
    lines = path.read_text().splitlines()
    by_step = {}
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as err:
            if number == len(lines):
                warnings.warn(f"{path}:{number}: a cut-off record is left out ({err})", RuntimeWarning, stacklevel=2)
                continue
            raise ValueError(f"{path}:{number}: not a JSON record ({err})") from None
        by_step[rec["step"]] = rec
    return [by_step[k] for k in sorted(by_step)]
