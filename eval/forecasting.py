"""Open-loop scoring of forecasts made during a rollout, under two protocols.

Forecasts are buffered as they are made and scored once their whole future has been
simulated, against ground truth taken from the world states and put in the ego frame of
the prediction time. A target is scored only with its full 2 s history and full 3 s future
observed; one that leaves early is dropped, never scored as zero error. Both protocols are
always reported:

- ``ego``: the ego vehicle (track 0) is the only target, as in the paper;
- ``all``: every forecast target, i.e. every vehicle inside the perception range at the
  prediction time (the forecasting module's target set).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from .. import frames
from ..types import FUTURE_STEPS, HISTORY_STEPS, Forecast
from ..world import WorldState
from .metrics import MISS_THRESHOLD_M, open_loop_metrics

PROTOCOLS = ("ego", "all")
EGO_TRACK = 0


@dataclass
class _Pending:
    """Forecasts made at one step, waiting for their future."""

    forecasts: dict[str, Forecast]
    ids: np.ndarray  # (n,) targets with a full history, the union over predictors
    to_ego: np.ndarray  # (3, 3) world -> ego frame at the prediction time
    truth: np.ndarray  # (n, FUTURE_STEPS, 2), filled one step at a time
    observed: np.ndarray  # (n,) bool: still present at every future step so far
    seen: int = 0


def protocol_ids(protocol: str, ids: np.ndarray) -> np.ndarray:
    """The scorable ids a protocol keeps."""
    if protocol == "ego":
        return ids[ids == EGO_TRACK]
    if protocol == "all":
        return ids
    raise ValueError(f"unknown protocol {protocol!r}; accepted: {list(PROTOCOLS)}")


def rows_of(track_ids: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Row of each wanted id in ``track_ids`` (all must be there)."""
    order = np.argsort(track_ids, kind="stable")
    return order[np.searchsorted(track_ids[order], wanted)]


class OpenLoopScorer:
    """Buffers one episode's forecasts and scores each once its future has been seen.

    Feed :meth:`add` every world state of the episode from the reset on, with the
    forecasts made at it; read per-sample metrics with :meth:`samples`.
    """

    def __init__(self, history_steps: int = HISTORY_STEPS, future_steps: int = FUTURE_STEPS,
                 miss_threshold: float = MISS_THRESHOLD_M):
        self.history_steps = history_steps
        self.future_steps = future_steps
        self.miss_threshold = miss_threshold
        self._pending: deque[_Pending] = deque()
        self._scores: dict[tuple[str, str], list[dict[str, np.ndarray]]] = {}
        self._ids = np.zeros(0, np.int64)  # ids of the last state, ascending
        self._streak = np.zeros(0, np.int64)  # consecutive states each has been present in

    def add(self, state: WorldState, forecasts: Mapping[str, Forecast]) -> None:
        for name in forecasts:
            for protocol in PROTOCOLS:
                self._scores.setdefault((name, protocol), [])
        self._advance(state)
        self._track(state)
        full = self._ids[self._streak >= self.history_steps]
        ids = np.unique(np.concatenate([np.zeros(0, np.int64), *(np.asarray(f.track_ids, np.int64) for f in forecasts.values())]))
        ids = ids[np.isin(ids, full)]
        if len(ids):
            n = len(ids)
            self._pending.append(_Pending(
                forecasts=dict(forecasts), ids=ids,
                to_ego=frames.world_to_ego_matrix(state.xy[0], state.heading[0]),
                truth=np.zeros((n, self.future_steps, 2)), observed=np.ones(n, bool),
            ))

    def samples(self) -> dict[tuple[str, str], dict[str, np.ndarray]]:
        """(predictor, protocol) -> metric name -> per-sample values ({} when none scored)."""
        out = {}
        for key, batches in self._scores.items():
            out[key] = {m: np.concatenate([b[m] for b in batches]) for m in batches[0]} if batches else {}
        return out

    def _track(self, state: WorldState) -> None:
        ids = np.asarray(state.track_ids, np.int64)
        before = np.zeros(len(ids), np.int64)
        if len(self._ids):
            rows = np.minimum(np.searchsorted(self._ids, ids), len(self._ids) - 1)
            before = np.where(self._ids[rows] == ids, self._streak[rows], 0)
        self._streak = before + 1
        self._ids = ids

    def _advance(self, state: WorldState) -> None:
        for p in self._pending:
            rows = state.index_of(p.ids)
            p.observed &= rows >= 0
            p.truth[:, p.seen] = frames.apply(p.to_ego, state.xy[np.maximum(rows, 0)])
            p.seen += 1
        while self._pending and self._pending[0].seen == self.future_steps:
            self._score(self._pending.popleft())

    def _score(self, p: _Pending) -> None:
        scorable = p.ids[p.observed]
        for name, forecast in p.forecasts.items():
            ids = np.asarray(forecast.track_ids, np.int64)
            for protocol in PROTOCOLS:
                wanted = protocol_ids(protocol, scorable[np.isin(scorable, ids)])
                if not len(wanted):
                    continue
                rows = rows_of(ids, wanted)
                truth = p.truth[rows_of(p.ids, wanted)]
                metrics = open_loop_metrics(forecast.trajectories[rows], forecast.probabilities[rows], truth,
                                            miss_threshold=self.miss_threshold)
                self._scores[(name, protocol)].append(metrics)


def sample_means(samples: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Mean of each metric over an episode's samples (NaN-aware, for horizon keys)."""
    return {m: float(np.nanmean(v)) for m, v in samples.items() if len(v)}
