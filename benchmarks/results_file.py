"""A benchmark's JSON results file: rows merged in as each run ends, written atomically."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

from benchmarks.machine import machine_description


def merge_row(path: Path, row: dict, same: Callable[[dict], bool]) -> dict:
    """Read ``path`` afresh (another benchmark process may have added rows since this one
    started), drop the rows ``same`` matches, append ``row`` (with its own ``"machine"``
    line: one file gathers rows from sessions on different machines), write the file
    atomically and return the payload ``{"machine", "runs"}``."""
    row = {**row, "machine": row.get("machine") or machine_description()}
    payload = {"machine": row["machine"], "runs": []}
    if path.is_file():
        payload = json.loads(path.read_text())
    payload["runs"] = [r for r in payload["runs"] if not same(r)] + [row]
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        f.write(json.dumps(payload, indent=1))
    os.replace(tmp, path)
    return payload


def merge_row_by(path: Path, row: dict, keys: tuple[str, ...]) -> dict:
    """``merge_row`` replacing the rows that agree with ``row`` on every one of ``keys``."""
    return merge_row(path, row, lambda r: all(r.get(k) == row[k] for k in keys))


def write_table(results: Path, title: str, payload: dict, table: str) -> str:
    """Write ``results``'s Markdown twin (``.md``): the title, the machine and ``table``;
    returns the text."""
    text = f"# {title}\n\nMachine: {payload['machine']}\n\n{table}\n"
    results.with_suffix(".md").write_text(text)
    return text
