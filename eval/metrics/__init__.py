"""Open-loop trajectory-forecasting metrics, Waymax-style: one concept per module.

Each metric is a pure numpy function returning one value per agent, shape (N,).
``make_metric(name)`` builds one by its report name; ``METRICS`` lists the standard set,
which is also what ``open_loop_metrics`` returns by default.

Vector-map detection (MapTR's Chamfer AP / mAP) lives in ``map_ap``: accumulate frames with
``MapAPAccumulator`` and read the keys listed by ``map_ap_keys``; ``AP_VARIANTS`` names MapTR's
buffer-filtered headline (the default) and the all-pairs variant.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from functools import partial

import numpy as np
from numpy.typing import NDArray

from .brier import brier_min_fde
from .displacement import (
    DEFAULT_K,
    STEP_SECONDS,
    ade_per_mode,
    fde_per_mode,
    horizon_steps,
    min_ade,
    min_ade_at,
    min_fde,
    min_fde_at,
    top_k,
    validate_inputs,
)
from .map_ap import (
    AP_VARIANTS,
    MAP_AP_CLASSES,
    MAP_AP_NUM_POINTS,
    MAP_AP_THRESHOLDS_M,
    MATCHING_MODES,
    MapAPAccumulator,
    average_precision,
    chamfer_distance_matrix,
    map_ap_key,
    map_ap_keys,
    map_ap_metrics,
    match_frame,
    resample_polylines,
)
from .miss_rate import MISS_THRESHOLD_M, misses
from .open_loop import DEFAULT_HORIZONS_S, DEFAULT_KS, metric_name, open_loop_metrics

# (trajectories (N, K, T, 2), probabilities (N, K), truth (N, T, 2), valid (N, T) | None) -> (N,)
MetricFn = Callable[..., NDArray[np.float64]]

METRICS: tuple[str, ...] = tuple(
    name
    for k in DEFAULT_KS
    for name in (
        *(metric_name(base, k) for base in ("minADE", "minFDE", "MR", "brierFDE")),
        *(metric_name(base, k, h) for h in DEFAULT_HORIZONS_S for base in ("minADE", "minFDE")),
    )
)

_NAME = re.compile(r"(?:(minADE|minFDE)_(\d+)(?:@(\d+(?:\.\d+)?)s)?|(MR|brierFDE)_(\d+))")


def _miss_rate_values(trajectories, probabilities, truth, valid=None, *, k):
    return misses(trajectories, probabilities, truth, valid, k=k).astype(np.float64)


def make_metric(name: str) -> MetricFn:
    """The metric called ``name``, as ``f(trajectories, probabilities, truth, valid=None)``.

    Accepts the names in METRICS and the same patterns for any K and horizon:
    ``minADE_<K>``, ``minFDE_<K>``, ``minADE_<K>@<h>s``, ``minFDE_<K>@<h>s``, ``MR_<K>``
    (per-agent 1.0 = miss, 2.0 m threshold), ``brierFDE_<K>``.
    """
    match = _NAME.fullmatch(name) if isinstance(name, str) else None
    if match is None:
        raise ValueError(
            f"unknown metric {name!r}; accepted: {', '.join(METRICS)}, or the patterns "
            "minADE_<K>[@<h>s], minFDE_<K>[@<h>s], MR_<K>, brierFDE_<K>"
        )
    disp, k_disp, horizon, other, k_other = match.groups()
    if other is not None:
        fn = {"MR": _miss_rate_values, "brierFDE": brier_min_fde}[other]
        return partial(fn, k=int(k_other))
    if horizon is None:
        return partial({"minADE": min_ade, "minFDE": min_fde}[disp], k=int(k_disp))
    at = {"minADE": min_ade_at, "minFDE": min_fde_at}[disp]
    h = float(horizon)

    def metric(trajectories, probabilities, truth, valid=None):
        return at(trajectories, probabilities, truth, h, valid, k=int(k_disp))

    return metric


__all__ = [
    "DEFAULT_HORIZONS_S",
    "DEFAULT_K",
    "DEFAULT_KS",
    "MAP_AP_CLASSES",
    "MAP_AP_NUM_POINTS",
    "MAP_AP_THRESHOLDS_M",
    "MATCHING_MODES",
    "AP_VARIANTS",
    "METRICS",
    "MISS_THRESHOLD_M",
    "STEP_SECONDS",
    "MapAPAccumulator",
    "MetricFn",
    "ade_per_mode",
    "average_precision",
    "brier_min_fde",
    "chamfer_distance_matrix",
    "fde_per_mode",
    "horizon_steps",
    "make_metric",
    "map_ap_key",
    "map_ap_keys",
    "map_ap_metrics",
    "match_frame",
    "metric_name",
    "min_ade",
    "min_ade_at",
    "min_fde",
    "min_fde_at",
    "misses",
    "open_loop_metrics",
    "resample_polylines",
    "top_k",
    "validate_inputs",
]
