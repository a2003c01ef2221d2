"""The step records of a run folder: records.jsonl, one JSON object per line."""
from __future__ import annotations

import json
from pathlib import Path


def read_records(folder: Path) -> list[dict]:
    """The step records of a run folder (records.jsonl), last record per step wins (resumed runs)."""
    by_step = {}
    for line in (Path(folder) / "records.jsonl").read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            by_step[rec["step"]] = rec
    return [by_step[k] for k in sorted(by_step)]
