"""Paired comparisons of two rows: "is A different from B, and by how much?".

Two flavours, for two kinds of units:

- :func:`paired_difference` (the closed loop): one number per (scenario, seed) episode on
  each side; the mean of the per-episode differences and its Student-t 95 % interval.
- :func:`paired_bootstrap` (the prediction table): per-episode *sums* of a per-agent metric
  and the agent counts, per training seed, on the same test episodes for both sides. The
  statistic is the table's: the agent-weighted mean over the episodes, averaged over seeds.
  A replicate resamples the episodes (with replacement, within each stratum, e.g. scenario)
  and the seed indices, the *same* draws for A and B, and recomputes ``A - B`` and ``100 (A /
  B - 1)``; the interval is the 2.5 and 97.5 percentiles of the replicates. A side with a
  single seed (a training-free row) is that seed in every replicate.

A difference whose interval holds 0 is no difference at this sample size
(:attr:`BootstrapDifference.holds_zero`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from .summary import mean_ci95

BOOTSTRAP_REPLICATES = 2000


@dataclass(frozen=True)
class PairedDifference:
    """``a - b`` of a metric over the seeds both rows ran (per-seed differences as units)."""

    metric: str
    mean: float
    ci95: float  # half-width, Student-t over the paired differences; NaN under two pairs
    n_pairs: int


def paired_difference(records: list[dict], metric: str, a: Mapping[str, str], b: Mapping[str, str],
                      scenarios: Sequence[str] | None = None) -> PairedDifference:
    """Mean and 95% interval of ``metric(a) - metric(b)`` paired by (scenario, seed).

    ``a`` and ``b`` select rows by record fields (``{"planner": "pdm", "predictor":
    "lane_following"}``); episodes missing from either side (or with a NaN metric) are left
    out. Pooling scenarios pairs within each scenario.
    """
    def side(select):
        out = {}
        for r in records:
            if all(r.get(k) == v for k, v in select.items()) and (scenarios is None or r["scenario"] in scenarios):
                value = r["metrics"].get(metric)
                if value is not None and not (isinstance(value, float) and math.isnan(value)):
                    out[(r["scenario"], r["seed"])] = float(value)
        return out

    left, right = side(a), side(b)
    diffs = [left[k] - right[k] for k in sorted(set(left) & set(right))]
    mean, ci = mean_ci95(diffs)
    return PairedDifference(metric, mean, ci, len(diffs))


@dataclass(frozen=True)
class BootstrapInterval:
    """A statistic and its 95 % percentile-bootstrap interval."""

    value: float
    low: float
    high: float

    @property
    def holds_zero(self) -> bool:
        return self.low <= 0.0 <= self.high


@dataclass(frozen=True)
class BootstrapDifference:
    """``A - B`` (absolute) and ``100 (A / B - 1)`` (percent), each with its interval."""

    absolute: BootstrapInterval
    percent: BootstrapInterval
    n_episodes: int
    n_seeds: int
    replicates: int

    @property
    def holds_zero(self) -> bool:
        return self.absolute.holds_zero


def episode_weights(strata: np.ndarray, replicates: int, rng: np.random.Generator) -> np.ndarray:
    """(replicates, E) how often each episode is drawn: per stratum, as many draws with
    replacement as it has episodes."""
    strata = np.asarray(strata)
    weights = np.zeros((replicates, len(strata)))
    for stratum in np.unique(strata):
        members = np.flatnonzero(strata == stratum)
        draws = rng.integers(0, len(members), (replicates, len(members)))
        np.add.at(weights, (np.arange(replicates)[:, None], members[draws]), 1.0)
    return weights


def seed_draws(n_seeds: int, replicates: int, rng: np.random.Generator) -> np.ndarray:
    """(replicates, S) seed indices drawn with replacement."""
    return rng.integers(0, n_seeds, (replicates, n_seeds))


def seed_averaged_means(sums: np.ndarray, counts: np.ndarray, weights: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """Per replicate: the mean over its drawn seeds of sum(w sums) / sum(w counts).

    sums (S, E), counts (E,), weights (R, E), seeds (R, S') indices into S (a single seed is
    used for every draw) -> (R,)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        per_seed = (weights @ sums.T) / (weights @ counts)[:, None]  # (R, S)
    if sums.shape[0] == 1:
        return per_seed[:, 0]
    return np.take_along_axis(per_seed, seeds, 1).mean(1)


def _check(sums: np.ndarray, counts: np.ndarray, strata: np.ndarray) -> None:
    if sums.ndim != 2 or sums.shape[1] != len(counts) or len(strata) != len(counts):
        raise ValueError(f"sums must be (seeds, episodes) with one count and one stratum per episode; got sums "
                         f"{sums.shape}, {len(counts)} counts, {len(strata)} strata")
    if not len(counts) or counts.sum() <= 0:
        raise ValueError("no scored agent in any episode: nothing to compare")


def _interval(point: float, replicates: np.ndarray) -> BootstrapInterval:
    low, high = np.nanquantile(replicates, [0.025, 0.975])
    return BootstrapInterval(float(point), float(low), float(high))


def bootstrap_mean(sums, counts, strata=None, replicates: int = BOOTSTRAP_REPLICATES, seed: int = 0) -> BootstrapInterval:
    """The seed-averaged, agent-weighted mean of one row and its interval (episodes and seeds resampled)."""
    sums, counts = np.atleast_2d(np.asarray(sums, np.float64)), np.asarray(counts, np.float64)
    strata = np.zeros(len(counts)) if strata is None else np.asarray(strata)
    _check(sums, counts, strata)
    rng = np.random.default_rng(seed)
    weights, seeds = episode_weights(strata, replicates, rng), seed_draws(sums.shape[0], replicates, rng)
    point = seed_averaged_means(sums, counts, np.ones((1, len(counts))), np.arange(sums.shape[0])[None])[0]
    return _interval(point, seed_averaged_means(sums, counts, weights, seeds))


def paired_bootstrap(a_sums, b_sums, counts, strata=None, replicates: int = BOOTSTRAP_REPLICATES,
                     seed: int = 0) -> BootstrapDifference:
    """``A - B`` of the seed-averaged, agent-weighted mean, resampled jointly (module doc).

    ``a_sums`` (Sa, E) and ``b_sums`` (Sb, E): per seed, the metric summed over each test
    episode's scored agents (the same episodes, in the same order, on both sides), ``counts``
    (E,) those agents; seed k of A pairs with seed k of B, so Sa == Sb unless one is 1.
    ``strata`` (E,) keeps each stratum's episode count in every replicate (default: one).
    Deterministic for a given ``seed``.
    """
    a, b = (np.atleast_2d(np.asarray(x, np.float64)) for x in (a_sums, b_sums))
    counts = np.asarray(counts, np.float64)
    strata = np.zeros(len(counts)) if strata is None else np.asarray(strata)
    _check(a, counts, strata)
    _check(b, counts, strata)
    if a.shape[0] != b.shape[0] and 1 not in (a.shape[0], b.shape[0]):
        raise ValueError(f"seeds pair by index: A has {a.shape[0]}, B {b.shape[0]} (equal, or one of them 1)")
    n_seeds = max(a.shape[0], b.shape[0])
    rng = np.random.default_rng(seed)
    weights, seeds = episode_weights(strata, replicates, rng), seed_draws(n_seeds, replicates, rng)
    everything = np.ones((1, len(counts))), np.arange(n_seeds)[None]
    point_a, point_b = (seed_averaged_means(x, counts, *everything)[0] for x in (a, b))
    rep_a, rep_b = (seed_averaged_means(x, counts, weights, seeds) for x in (a, b))
    with np.errstate(invalid="ignore", divide="ignore"):
        percent = 100.0 * (rep_a / rep_b - 1.0)
    return BootstrapDifference(_interval(point_a - point_b, rep_a - rep_b),
                               _interval(100.0 * (point_a / point_b - 1.0), percent),
                               n_episodes=len(counts), n_seeds=n_seeds, replicates=replicates)
