"""A frozen dataclass config that round-trips through a checkpoint's plain dict."""

from __future__ import annotations

from dataclasses import asdict, fields, replace


class DictConfig:
    """Mixed into a frozen dataclass: ``to_dict``, ``from_dict`` (lists back to tuples,
    unknown fields refused by name) and ``replace``."""

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict):
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields {sorted(unknown)}; accepted: {sorted(known)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    def replace(self, **changes):
        return replace(self, **changes)
