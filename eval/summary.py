"""Aggregating episode records: mean and 95% confidence interval over episodes.

Episodes, not samples, are the unit: samples within an episode are strongly correlated
(overlapping windows of one rollout), so the interval is a Student-t interval over the
per-episode means (n - 1 degrees of freedom; undefined for a single episode). Episodes that
produced no samples (too short for 2 s of history plus 3 s of future) carry no metric
values and drop out of the metric means; their timings still count.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Iterable

import numpy as np

from ..atomic import write_csv_atomic, write_json_atomic
from .forecasting import PROTOCOLS

CI_METHOD = "95% Student-t interval over per-episode means (n-1 dof): mean +/- ci95"
TABLE_COLUMNS = ("minADE_6", "minFDE_6", "MR_6", "minFDE_1", "predict_ms")


@dataclass(frozen=True)
class SummaryRow:
    scenario: str
    predictor: str
    protocol: str
    metric: str  # an open-loop metric, or "<stage>_ms" for a timing median
    mean: float
    ci95: float  # half-width; NaN with one episode
    n_episodes: int  # episodes that contribute a value
    n_samples: int  # scored targets over those episodes


def mean_ci95(values: Iterable[float]) -> tuple[float, float]:
    """Mean and the half-width of its 95% Student-t confidence interval."""
    v = np.asarray(list(values), np.float64)
    if len(v) == 0:
        return math.nan, math.nan
    if len(v) == 1:
        return float(v[0]), math.nan
    from scipy import stats  # here, not at the top: workers import this module (through the runner) but never summarise

    half = stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v))
    return float(v.mean()), float(half)


def _order(record: dict) -> tuple:
    return record["scenario"], record["predictor"], PROTOCOLS.index(record["protocol"]), record["seed"]


def _rows(key: tuple[str, str, str], records: list[dict], field: str, suffix: str = "") -> list[SummaryRow]:
    names = list(dict.fromkeys(name for r in records for name in r[field]))
    out = []
    for name in names:
        have = [r for r in records if name in r[field]]
        mean, ci = mean_ci95(r[field][name] for r in have)
        out.append(SummaryRow(*key, name + suffix, mean, ci, len(have), sum(r["n_samples"] for r in have)))
    return out


def summarize(records: list[dict]) -> list[SummaryRow]:
    """One row per scenario x predictor x protocol x metric, then one per timing stage."""
    groups: dict[tuple[str, str, str], list[dict]] = {}
    for r in sorted(records, key=_order):
        groups.setdefault((r["scenario"], r["predictor"], r["protocol"]), []).append(r)
    rows = []
    for key, group in groups.items():
        rows += _rows(key, [r for r in group if r["n_samples"] > 0], "metrics")
        rows += _rows(key, group, "timings_ms", "_ms")
    return rows


def _cell(row: SummaryRow | None) -> str:
    if row is None:
        return "-"
    if math.isnan(row.ci95):
        return f"{row.mean:.3f}"
    return f"{row.mean:.3f} ± {row.ci95:.3f}"


def format_table(rows: list[SummaryRow], columns: tuple[str, ...] = TABLE_COLUMNS) -> str:
    """A compact table: one line per scenario x predictor x protocol, mean ± 95% CI."""
    cells: dict[tuple[str, str, str], dict[str, SummaryRow]] = {}
    for r in rows:
        cells.setdefault((r.scenario, r.predictor, r.protocol), {})[r.metric] = r
    head = ["scenario", "predictor", "protocol", "episodes", "samples", *columns]
    body = []
    for (scenario, predictor, protocol), by_metric in cells.items():
        scored = [r for r in by_metric.values() if not r.metric.endswith("_ms")]
        episodes = max((r.n_episodes for r in by_metric.values()), default=0)
        samples = max((r.n_samples for r in scored), default=0)
        body.append([scenario, predictor, protocol, str(episodes), str(samples), *(_cell(by_metric.get(c)) for c in columns)])
    widths = [max(len(line[i]) for line in [head, *body]) for i in range(len(head))]
    fmt = lambda line: "  ".join(c.ljust(w) if i < 3 else c.rjust(w) for i, (c, w) in enumerate(zip(line, widths)))
    return "\n".join([fmt(head), "-" * len(fmt(head)), *map(fmt, body), f"({CI_METHOD})"])


def _json_value(x):
    return None if isinstance(x, float) and math.isnan(x) else x


def write_summary(rows: list[SummaryRow], out_dir: Path) -> tuple[Path, Path]:
    """summary.json (with the CI method) and summary.csv (one row per metric), every metric."""
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, csv_path = out_dir / "summary.json", out_dir / "summary.csv"
    payload = {"ci": CI_METHOD, "rows": [{k: _json_value(v) for k, v in asdict(r).items()} for r in rows]}
    write_json_atomic(json_path, payload)
    write_rows_csv(csv_path, SummaryRow, rows)
    return json_path, csv_path


def write_rows_csv(path: Path, row_type: type, rows: list) -> Path:
    """One CSV line per dataclass row, its fields as the header; written atomically."""
    names = [f.name for f in fields(row_type)]
    return write_csv_atomic(path, names, ([getattr(r, n) for n in names] for r in rows))
