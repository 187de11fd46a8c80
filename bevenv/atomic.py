"""Files that are either wholly written or not there: write beside, fsync, rename.

A reader never sees half a summary, even when the disk fills or the process is killed in
the middle of a write: the old file stays until the new one is complete.
"""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path


def write_bytes_atomic(path: str | Path, blob: bytes) -> Path:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with tmp.open("wb") as f:
            f.write(blob)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_text_atomic(path: str | Path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode())


def write_json_atomic(path: str | Path, obj, **dumps_kwargs) -> Path:
    return write_text_atomic(path, json.dumps(obj, **{"indent": 1, **dumps_kwargs}) + "\n")


def write_csv_atomic(path: str | Path, header: list[str], rows) -> Path:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(header)
    writer.writerows(rows)
    return write_text_atomic(path, buffer.getvalue())


def check_writable(path: str | Path) -> Path:
    """Make the folder of an output file and prove it takes a file, before any work is
    done (so a long run never ends in a PermissionError); ValueError naming it otherwise."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        probe = path.with_name(f".{path.name}.{os.getpid()}.probe")
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise ValueError(f"cannot write {path}: {err.strerror or err}") from None
    return path
