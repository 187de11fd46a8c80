"""Files that cannot be silently corrupt: content hashes, atomic writes, errors naming the file.

Every dataset or feature-cache shard is a ``.npz`` whose sha256 and size the folder's
manifest records; :func:`read_npz` checks both before it parses a byte, and reads every
array it returns to its end, where ZIP checks its CRC-32 (the only check a shard from before
hashes were recorded gets). Everything that is wrong with a file is a
:class:`BadFileError`, a ``ValueError`` whose message starts with the file's path.
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ZIP_MAGIC = b"PK\x03\x04"  # .npz and torch.save files are zip archives


class BadFileError(ValueError):
    """A file or folder that is missing, unreadable, of the wrong kind or corrupt."""

    def __init__(self, path: str | Path, problem: str, fix: str | None = None):
        self.path, self.problem, self.fix = Path(path), problem, fix
        super().__init__(f"{path}: {problem}" + (f"; {fix}" if fix else ""))


def sha256_bytes(blob: bytes) -> str:
    return hashlib.sha256(blob).hexdigest()


def file_record(blob: bytes) -> dict:
    """What a manifest records of a file written from ``blob``."""
    return {"sha256": sha256_bytes(blob), "bytes": len(blob)}


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def read_json(path: str | Path, fix: str | None = None):
    path = Path(path)
    try:
        return json.loads(path.read_bytes())
    except FileNotFoundError:
        raise BadFileError(path, "does not exist", fix) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise BadFileError(path, f"is not readable JSON ({err}): truncated or corrupt", fix) from err


def read_verified(path: str | Path, record: dict | None, fix: str | None = None) -> bytes:
    """The bytes of ``path``, refused unless they match ``record`` (sha256 and size; None:
    nothing recorded, so nothing to compare)."""
    path = Path(path)
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        raise BadFileError(path, "does not exist", fix) from None
    except OSError as err:
        raise BadFileError(path, f"cannot be read ({err.strerror})", fix) from err
    if not blob:
        raise BadFileError(path, "is empty (0 bytes)", fix)
    if record is None:
        return blob
    if len(blob) != record["bytes"]:
        raise BadFileError(path, f"is {len(blob)} bytes where {record['bytes']} were written: truncated or overwritten", fix)
    digest = sha256_bytes(blob)
    if digest != record["sha256"]:
        raise BadFileError(path, f"content hash {digest[:16]}... is not the {record['sha256'][:16]}... recorded when it "
                                 "was written: the file is corrupt", fix)
    return blob


def parse_npz(path: str | Path, blob: bytes, keys=None, fix: str | None = None) -> dict[str, np.ndarray]:
    """The arrays ``keys`` (default: all) of the ``.npz`` bytes ``blob`` read from ``path``,
    each read to its end (where ZIP checks its CRC-32)."""
    if not blob.startswith(ZIP_MAGIC):
        raise BadFileError(path, "is not a .npz shard (no zip header): another kind of file, or its first bytes are corrupt", fix)
    try:
        with np.load(io.BytesIO(blob), allow_pickle=False) as z:
            wanted = z.files if keys is None else list(keys)
            missing = [k for k in wanted if k not in z.files]
            if not missing:
                return {k: z[k] for k in wanted}
            members = z.files
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError) as err:
        raise BadFileError(path, f"is not a readable .npz shard ({err})", fix) from err
    raise BadFileError(path, f"has no array {missing[0]!r} (it holds {sorted(members)})")


def read_npz(path: str | Path, record: dict | None = None, keys=None, fix: str | None = None) -> dict[str, np.ndarray]:
    return parse_npz(path, read_verified(path, record, fix), keys, fix)


@dataclass(frozen=True)
class Shard:
    """A ``.npz`` on disk and what its manifest recorded of it (``record`` None: written
    before hashes were recorded, so only ZIP's CRC-32 can catch damage)."""

    path: Path
    record: dict | None
    fix: str | None = None  # how to repair it, for the error message

    def read(self, keys=None) -> dict[str, np.ndarray]:
        return read_npz(self.path, self.record, keys, self.fix)

    def verify_or_remove(self) -> dict | None:
        """For a resume: the shard's record if it is whole (its hash checked, or with none
        recorded every member read), else None, the file removed with a warning."""
        if not self.path.exists():
            return None
        try:
            blob = read_verified(self.path, self.record)
            if self.record is None:
                parse_npz(self.path, blob)
        except BadFileError as err:
            warnings.warn(f"{err}: writing it again", stacklevel=2)
            self.path.unlink()
            return None
        return self.record or file_record(blob)
