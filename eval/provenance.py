"""What produced a result: a fingerprint on every record, checked when a run resumes.

A record's ``producer`` names the bevenv version, the predictor (its registry spec, the
class, a hash of its source or the version of the distribution that ships it, the
content hash of every checkpoint it loaded) and the perception module in front of it
(its checkpoint's content hash). A run that resumes into a folder whose records were
made by another producer under the same name is refused, naming what changed, instead
of reprinting stale numbers.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import sys
from functools import lru_cache
from pathlib import Path

PACKAGE = "bevenv"


def package_version() -> str:
    try:
        return importlib.metadata.version(PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


@lru_cache(maxsize=256)
def _file_sha256(path: str, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_sha256(path: str | Path) -> str:
    """Content hash of a file (cached while its size and mtime stay the same)."""
    p = Path(path).resolve()
    st = p.stat()
    return _file_sha256(str(p), st.st_size, st.st_mtime_ns)


@lru_cache(maxsize=1)
def _distributions_by_package() -> dict[str, list[str]]:
    return importlib.metadata.packages_distributions()  # scans every installed distribution: once


def _distribution_of(module_name: str) -> str | None:
    top = module_name.split(".")[0]
    names = _distributions_by_package().get(top, [])
    for name in names:
        if name != PACKAGE:
            return f"{name} {importlib.metadata.version(name)}"
    return None


def code_identity(obj) -> dict:
    """The code behind an object: its class, and the distribution that ships it (name and
    version) or, for bevenv's own and unpackaged code, a hash of the ``.py`` files beside
    the module that defines it (its package: a predictor's own modules change it)."""
    cls = type(obj)
    identity = {"class": f"{cls.__module__}.{cls.__qualname__}"}
    dist = _distribution_of(cls.__module__)
    if dist is not None:
        identity["distribution"] = dist
        return identity
    source = getattr(sys.modules.get(cls.__module__), "__file__", None)
    if source is None:
        identity["source_sha256"] = "unknown"
        return identity
    h = hashlib.sha256()
    for path in sorted(Path(source).parent.glob("*.py")):
        h.update(path.name.encode() + b"\0" + bytes.fromhex(file_sha256(path)))
    identity["source_sha256"] = h.hexdigest()
    return identity


def component_fingerprint(spec: str | None, obj) -> dict:
    """A predictor or planner as a dict of plain values: ``spec`` is its registry spec
    (``name`` or ``name:ARG``; an ARG naming a file adds that file's hash), and an object
    with a ``fingerprint()`` method adds what it returns (e.g. the checkpoint it loaded)."""
    out = {"spec": spec if spec is not None else getattr(obj, "name", type(obj).__name__), **code_identity(obj)}
    arg = (spec or "").partition(":")[2]
    if arg and Path(arg).is_file():
        out["arg_sha256"] = file_sha256(arg)
    extra = getattr(obj, "fingerprint", None)
    if callable(extra):
        out.update(extra())
    return out


def producer(predictor: dict, perception=None, **settings) -> dict:
    """The fingerprint a record carries: version, predictor, perception and run settings."""
    out = {"bevenv": package_version(), "predictor": predictor}
    if perception is not None:
        extra = getattr(perception, "fingerprint", None)
        out["perception"] = {**code_identity(perception), **(extra() if callable(extra) else {})}
    out.update(settings)
    return out


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        out.update(_flatten(v, key + ".") if isinstance(v, dict) else {key: v})
    return out


def differences(old: dict | None, new: dict) -> list[str]:
    """``key: old -> new`` for each value that differs (hashes shortened)."""
    if old is None:
        return ["no fingerprint (written by an older bevenv)"]
    a, b = _flatten(old), _flatten(new)
    short = lambda v: v[:12] if isinstance(v, str) and len(v) == 64 else v
    return [f"{k}: {short(a.get(k))} -> {short(b.get(k))}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def predictor_label(record: dict) -> str | None:
    return record.get("predictor")


def stale_records(records: list[dict], producers: dict[str, dict], key=predictor_label) -> dict[str, list[str]]:
    """For each label (``key(record)``) whose records on disk were made by another producer:
    what changed."""
    out: dict[str, list[str]] = {}
    for r in records:
        label = key(r)
        if label in producers and label not in out and r.get("producer") != producers[label]:
            out[label] = differences(r.get("producer"), producers[label])
    return out


def refuse_or_drop_stale(records: list[dict], producers: dict[str, dict], path: Path, overwrite: bool,
                         key=predictor_label) -> list[dict]:
    """The records to keep: stale ones are dropped with ``overwrite``, else refused."""
    stale = stale_records(records, producers, key)
    if not stale:
        return records
    if overwrite:
        return [r for r in records if key(r) not in stale]
    what = "; ".join(f"{label!r} ({', '.join(changes)})" for label, changes in stale.items())
    raise ValueError(f"{path} holds results of {what} made by another producer than this run's: "
                     "rerun with --overwrite to replace them, or use another --out")
