"""The run folder's logs: ``log.csv`` (one row per logged training step) and ``val.jsonl`` (one
record per epoch), kept consistent with the checkpoint a run resumes from."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any


def truncate_logs(run_dir: Path, step: int) -> None:
    """Drop ``log.csv`` / ``val.jsonl`` rows after ``step``: a run interrupted after its last
    checkpoint logged steps that the resumed run recomputes (they would appear twice)."""
    log_path = run_dir / "log.csv"
    if log_path.exists():
        with open(log_path, newline="") as fh:
            rows = list(csv.DictReader(fh))
        kept = [r for r in rows if int(float(r["step"])) <= step]
        if len(kept) < len(rows):
            with open(log_path, "w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(kept)
    val_path = run_dir / "val.jsonl"
    if val_path.exists():
        lines = [ln for ln in val_path.read_text().splitlines() if ln.strip()]
        kept_lines = [ln for ln in lines if json.loads(ln)["step"] <= step]
        if len(kept_lines) < len(lines):
            val_path.write_text("".join(ln + "\n" for ln in kept_lines))


def append_csv(path: Path, row: dict[str, Any]) -> None:
    """One row appended to a CSV file (with a header row when the file is new)."""
    new = not path.exists()
    with open(path, "a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def append_jsonl(path: Path, record: dict[str, Any]) -> None:
    """One JSON record appended as a line."""
    with open(path, "a") as fh:
        fh.write(json.dumps(record) + "\n")
