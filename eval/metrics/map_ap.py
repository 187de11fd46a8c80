"""Vector-map detection AP with Chamfer-distance matching, as in MapTR's evaluation.

The protocol of MapTR (Liao et al., ICLR 2023), kept by MapTRv2, StreamMapNet and Gu et al.
(ECCV 2024):

1. Every predicted and ground-truth polyline is resampled to ``num_points`` points (100 by
   default) evenly spaced by arc length along its given vertices.
2. The distance between a prediction and a ground truth is the symmetric Chamfer distance
   ``(mean_pred min_gt |p - g| + mean_gt min_pred |p - g|) / 2`` in metres.
3. Matching is per class, per threshold and within one frame: the frame's predictions are
   visited by score, highest first. ``matching="maptr"`` (the default, MapTR's
   ``custom_tpfp_gen`` and mmdet's VOC rule) takes the prediction's nearest ground truth
   among all of the frame's; if that distance is <= the threshold and the ground truth is
   still free, the prediction is a true positive and claims it, otherwise it is a false
   positive. ``matching="best_unmatched"`` instead takes the nearest ground truth that is
   still free, so a duplicate may fall back to a second ground truth within the threshold.
4. All predictions of a class over all frames are ranked by score (ties keep the order
   they were added in) and AP is mmdet's ``average_precision(mode="area")``: the area under
   the precision-recall curve after making precision monotone non-increasing.
5. ``AP_<class>`` is the mean of the class's AP over the thresholds (0.5, 1.0, 1.5 m) and
   ``mAP`` the mean of those over the classes; ``mAP@<t>`` is the mean over the classes at
   one threshold.

Two variants (``variant=``, ``bevenv eval-map --ap-variant``):

- ``"maptr"`` (the default) is MapTR's headline number. Only pairs whose buffers intersect
  are scored (``polyline_buffer``: each resampled polyline buffered by a 2 m radius, flat
  caps, mitre joins, as MapTR's ``custom_polyline_score`` does with shapely; the band is 4 m
  wide and ends square at the polyline's ends); any other pair never matches, as MapTR's
  score of -100 for it never does. So GT (0,0)-(1,0) and a prediction (1.1,0)-(2.1,0) do not
  match at any threshold although their Chamfer distance is 0.6 m, and a zero-length
  polyline (empty buffer) matches nothing. A class with no ground truth in the evaluated set
  has AP 0 and counts in every mean, as in MapTR's ``NuscMap_chamfer/mAP =
  cls_aps.mean(0).mean()`` (its ``average_precision`` gives 0 for such a class: recall is
  0 / eps). MapTR's per-threshold table printed by ``eval_map`` averages only the classes
  with ground truth; here ``mAP@<t>`` counts every class like the headline, so ``mAP`` is
  the mean of the ``mAP@<t>``.
- ``"all-pairs"`` scores every pair (the project's metric before MapTR's pre-filter was
  added) and leaves classes without ground truth out: their AP is NaN and the means run over
  the classes that have ground truth (NaN when none has).

Matching happens in ``MapAPAccumulator.add`` as frames come, since it never looks across
frames; only (score, true-positive-per-threshold) pairs and ground-truth counts are kept,
so memory grows by a few bytes per prediction. One accumulator can keep several variants
from the same frames (``variants=``): the Chamfer distances are computed once.

Differences from MapTR's code: pairs whose Chamfer distance is above the largest threshold
are not tested for buffer intersection, since they cannot match either way; the buffer
geometry agrees with GEOS to within ``r / 100`` (see ``polyline_buffer``). MapTR sorts with
``np.argsort`` (unstable), so its order of equal scores is arbitrary; here it is stable.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
from numpy.typing import NDArray

from bevenv.types import MapClass, VectorMap

from .polyline_buffer import MAPTR_BUFFER_RADIUS_M, buffers_meet_matrix

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

MAP_AP_THRESHOLDS_M: tuple[float, ...] = (0.5, 1.0, 1.5)
MAP_AP_CLASSES: tuple[MapClass, ...] = (MapClass.DIVIDER, MapClass.BOUNDARY, MapClass.PED_CROSSING)
MAP_AP_NUM_POINTS = 100  # MapTR's fixed sample count for evaluation
MATCHING_MODES: tuple[str, ...] = ("maptr", "best_unmatched")
AP_VARIANTS: tuple[str, ...] = ("maptr", "all-pairs")  # the first is the default

_CHUNK_ELEMENTS = 1 << 22  # bound on the (pairs, n, m) squared-distance block per step
_KNOWN_CLASSES = frozenset(int(c) for c in MapClass)


# --- names -----------------------------------------------------------------------------


def _threshold_text(threshold: float) -> str:
    text = f"{float(threshold):g}"
    return text if any(ch in text for ch in ".e") else f"{text}.0"


def map_ap_key(cls: MapClass | int | None, threshold: float | None = None) -> str:
    """Report key: ``AP_divider@0.5``, ``AP_divider`` (mean over thresholds), ``mAP@1.0``,
    ``mAP`` (``cls=None``)."""
    base = "mAP" if cls is None else f"AP_{MapClass(int(cls)).name.lower()}"
    return base if threshold is None else f"{base}@{_threshold_text(threshold)}"


def map_ap_keys(
    classes: Sequence[MapClass | int] = MAP_AP_CLASSES,
    thresholds: Sequence[float] = MAP_AP_THRESHOLDS_M,
) -> tuple[str, ...]:
    """Every key ``MapAPAccumulator.compute`` returns for these classes and thresholds."""
    keys = [map_ap_key(c, t) for c in classes for t in (*thresholds, None)]
    keys += [map_ap_key(None, t) for t in (*thresholds, None)]
    return tuple(keys)


# --- validation ------------------------------------------------------------------------


def _check_points(points: NDArray, what: str) -> FloatArray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 3 or pts.shape[-1] != 2 or pts.shape[1] < 2:
        raise ValueError(
            f"{what} must have shape (M, P, 2) with P >= 2 vertices per polyline; got {pts.shape}"
        )
    if not np.isfinite(pts).all():
        raise ValueError(f"{what} must be finite; found NaN or inf")
    return pts


def _check_num_points(num_points: int) -> int:
    if (
        isinstance(num_points, bool)
        or not isinstance(num_points, (int, np.integer))
        or num_points < 2
    ):
        raise ValueError(f"num_points must be an integer >= 2; got {num_points!r}")
    return int(num_points)


def _check_thresholds(thresholds: Sequence[float]) -> FloatArray:
    thr = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    if thr.size == 0 or not np.isfinite(thr).all() or (thr <= 0).any():
        raise ValueError(
            f"thresholds must be a non-empty sequence of finite distances > 0 m; got {thresholds!r}"
        )
    if np.unique(thr).size != thr.size:
        raise ValueError(f"thresholds must be distinct; got {thresholds!r}")
    return thr


def _check_classes(classes: Iterable[MapClass | int]) -> tuple[MapClass, ...]:
    out = []
    for c in classes:
        integer = isinstance(c, (int, np.integer)) and not isinstance(c, bool)
        if not integer or int(c) not in _KNOWN_CLASSES:
            raise ValueError(
                f"unknown map class {c!r}; accepted: "
                + ", ".join(f"{m.name}={m.value}" for m in MapClass)
            )
        out.append(MapClass(int(c)))
    if not out:
        raise ValueError("classes must name at least one MapClass")
    if len(set(out)) != len(out):
        raise ValueError(f"classes must be distinct; got {[c.name for c in out]}")
    return tuple(out)


def _check_matching(matching: str) -> str:
    if matching not in MATCHING_MODES:
        raise ValueError(f"unknown matching {matching!r}; accepted: {', '.join(MATCHING_MODES)}")
    return matching


def _check_variant(variant: str) -> str:
    if variant not in AP_VARIANTS:
        raise ValueError(f"unknown AP variant {variant!r}; accepted: {', '.join(AP_VARIANTS)}")
    return variant


def _check_variants(variants: Sequence[str]) -> tuple[str, ...]:
    if isinstance(variants, str):
        raise ValueError(f"variants must be a sequence of AP variants, e.g. ({variants!r},)")
    out = tuple(_check_variant(v) for v in variants)
    if not out or len(set(out)) != len(out):
        raise ValueError(f"variants must name distinct AP variants, at least one; got {variants!r}")
    return out


def _check_map(
    vector_map: VectorMap, what: str
) -> tuple[FloatArray, NDArray[np.int64], FloatArray]:
    """(points (M, P, 2) float64, classes (M,) int64, scores (M,) float64; 1.0 when None)."""
    if not isinstance(vector_map, VectorMap):
        raise ValueError(
            f"{what} must be a bevenv.types.VectorMap; got {type(vector_map).__name__}"
        )
    pts = _check_points(vector_map.points, f"{what}.points")
    m = pts.shape[0]
    cls = np.asarray(vector_map.classes)
    if cls.shape != (m,) or (m and not np.issubdtype(cls.dtype, np.integer)):
        raise ValueError(
            f"{what}.classes must be an integer array of shape (M,) = ({m},); "
            f"got shape {cls.shape}, dtype {cls.dtype}"
        )
    cls = cls.astype(np.int64)
    unknown = sorted(set(cls.tolist()) - _KNOWN_CLASSES)
    if unknown:
        raise ValueError(
            f"{what}.classes holds unknown map class(es) {unknown}; accepted: "
            + ", ".join(f"{c.name}={c.value}" for c in MapClass)
        )
    if vector_map.scores is None:
        scores = np.ones(m, np.float64)
    else:
        scores = np.asarray(vector_map.scores, dtype=np.float64)
        if scores.shape != (m,):
            raise ValueError(f"{what}.scores must have shape (M,) = ({m},); got {scores.shape}")
        if not np.isfinite(scores).all():
            raise ValueError(f"{what}.scores must be finite; found NaN or inf")
    return pts, cls, scores


# --- geometry --------------------------------------------------------------------------


def resample_polylines(points: NDArray, num_points: int = MAP_AP_NUM_POINTS) -> FloatArray:
    """(M, P, 2) polylines -> (M, num_points, 2), evenly spaced by arc length.

    Both ends are kept; repeated vertices are fine; a polyline of zero length becomes
    ``num_points`` copies of its first vertex. A closed polygon (last vertex = first) is
    sampled along its whole boundary.
    """
    pts = _check_points(points, "points")
    num = _check_num_points(num_points)
    m, p, _ = pts.shape
    if m == 0:
        return np.zeros((0, num, 2), np.float64)
    seg = np.linalg.norm(np.diff(pts, axis=1), axis=-1)  # (M, P-1)
    s = np.concatenate([np.zeros((m, 1)), np.cumsum(seg, axis=1)], axis=1)  # (M, P)
    targets = s[:, -1:] * np.linspace(0.0, 1.0, num)[None, :]  # (M, num)
    # Segment of each target: the last vertex at or before it, kept off the final vertex.
    idx = (s[:, None, :] <= targets[:, :, None]).sum(axis=-1) - 1
    idx = np.clip(idx, 0, p - 2)
    rows = np.arange(m)[:, None]
    length = seg[rows, idx]
    frac = np.where(length > 0, (targets - s[rows, idx]) / np.where(length > 0, length, 1.0), 0.0)
    frac = np.clip(frac, 0.0, 1.0)[..., None]
    return pts[rows, idx] * (1.0 - frac) + pts[rows, idx + 1] * frac


def _chamfer_pairs(pred: FloatArray, gt: FloatArray) -> FloatArray:
    """(K,) symmetric Chamfer distance between pred[k] (K, n, 2) and gt[k] (K, m, 2)."""
    k, n, _ = pred.shape
    m = gt.shape[1]
    out = np.empty(k, np.float64)
    step = max(1, _CHUNK_ELEMENTS // max(1, n * m))
    for start in range(0, k, step):
        a, b = pred[start : start + step], gt[start : start + step]
        d2 = (a[:, :, None, 0] - b[:, None, :, 0]) ** 2 + (a[:, :, None, 1] - b[:, None, :, 1]) ** 2
        pred_to_gt = np.sqrt(d2.min(axis=2)).mean(axis=1)
        gt_to_pred = np.sqrt(d2.min(axis=1)).mean(axis=1)
        out[start : start + step] = 0.5 * (pred_to_gt + gt_to_pred)
    return out


def _box_gap(pred: FloatArray, gt: FloatArray) -> FloatArray:
    """(P, G) distance between axis-aligned bounding boxes, a lower bound on Chamfer."""
    plo, phi = pred.min(axis=1), pred.max(axis=1)  # (P, 2)
    glo, ghi = gt.min(axis=1), gt.max(axis=1)
    gap = np.maximum(0.0, np.maximum(glo[None] - phi[:, None], plo[:, None] - ghi[None]))
    return np.linalg.norm(gap, axis=-1)


def _check_distance(value: float | None, name: str) -> None:
    if value is not None and not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite distance > 0 m; got {value!r}")


def _outside_buffers_to_inf(
    distances: FloatArray, pred: FloatArray, gt: FloatArray, radius: float
) -> FloatArray:
    """``distances`` with ``inf`` for every pair whose buffers of ``radius`` do not meet."""
    meet = buffers_meet_matrix(pred, gt, np.isfinite(distances), radius)
    return np.where(meet, distances, np.inf)


def chamfer_distance_matrix(
    pred_points: NDArray,
    gt_points: NDArray,
    max_distance: float | None = None,
    buffer_radius: float | None = None,
) -> FloatArray:
    """(P, G) symmetric Chamfer distance in metres between every prediction and ground truth.

    ``pred_points`` (P, n, 2) and ``gt_points`` (G, m, 2) are compared point set to point
    set as given (resample them first for MapTR's metric). With ``max_distance``, every pair
    further apart than that is ``inf`` (pairs whose bounding boxes are further apart are not
    even computed: their Chamfer distance exceeds the gap). With ``buffer_radius`` (MapTR:
    2 m), every pair whose flat-capped, mitre-joined buffers of that radius do not intersect
    is ``inf`` too (``polyline_buffer``).
    """
    pred = _check_points(pred_points, "pred_points")
    gt = _check_points(gt_points, "gt_points")
    _check_distance(max_distance, "max_distance")
    _check_distance(buffer_radius, "buffer_radius")
    out = np.full((pred.shape[0], gt.shape[0]), np.inf)
    if out.size == 0:
        return out
    if max_distance is None:
        pi, gi = np.indices(out.shape).reshape(2, -1)
    else:
        pi, gi = np.nonzero(_box_gap(pred, gt) <= max_distance)
    out[pi, gi] = _chamfer_pairs(pred[pi], gt[gi])
    if max_distance is not None:
        out[out > max_distance] = np.inf
    if buffer_radius is not None:
        out = _outside_buffers_to_inf(out, pred, gt, buffer_radius)
    return out


# --- matching and AP -------------------------------------------------------------------


def match_frame(
    distances: NDArray,
    scores: NDArray,
    thresholds: Sequence[float] = MAP_AP_THRESHOLDS_M,
    matching: str = "maptr",
) -> BoolArray:
    """(P, T) bool: prediction p is a true positive at threshold t, within one frame.

    ``distances`` (P, G) are Chamfer distances (``inf`` = never matches), ``scores`` (P,).
    Predictions are visited by score, highest first (ties in given order); see the module
    docstring for the two ``matching`` rules. A distance equal to the threshold matches, as
    in MapTR. No prediction claims a ground truth another one already holds.
    """
    thr = _check_thresholds(thresholds)
    matching = _check_matching(matching)
    dist = np.asarray(distances, dtype=np.float64)
    sc = np.asarray(scores, dtype=np.float64)
    if dist.ndim != 2 or sc.shape != (dist.shape[0],):
        raise ValueError(
            f"distances must be (P, G) and scores (P,) with the same P; "
            f"got {dist.shape} and {sc.shape}"
        )
    if np.isnan(dist).any() or (dist < 0).any():
        raise ValueError("distances must be >= 0 (inf allowed); found NaN or a negative value")
    num_pred, num_gt = dist.shape
    tp = np.zeros((num_pred, thr.size), dtype=bool)
    if num_pred == 0 or num_gt == 0:
        return tp
    order = np.argsort(-sc, kind="stable")
    if matching == "maptr":
        nearest = dist.argmin(axis=1)[order]
        nearest_dist = dist.min(axis=1)[order]
        for t, threshold in enumerate(thr):
            within = np.flatnonzero(nearest_dist <= threshold)
            # The first (highest-scoring) prediction pointing at each ground truth wins it.
            _, first = np.unique(nearest[within], return_index=True)
            tp[order[within[first]], t] = True
        return tp
    for t, threshold in enumerate(thr):
        free = np.ones(num_gt, dtype=bool)
        for p in order:
            candidates = np.where(free, dist[p], np.inf)
            g = int(candidates.argmin())
            if candidates[g] <= threshold:
                free[g] = False
                tp[p, t] = True
    return tp


def average_precision(tp: NDArray, num_gt: int) -> float:
    """AP of a ranked list (best score first) of true-positive flags against ``num_gt``.

    mmdet's ``average_precision(mode="area")`` as used by MapTR: recall r_i = TP_i / num_gt,
    precision p_i = TP_i / i, both padded as r = [0, r..., 1], p = [0, p..., 0]; precision is
    replaced by its running maximum from the right (monotone non-increasing envelope) and
    AP = sum over recall steps of (r[i+1] - r[i]) * p[i+1]. An empty list gives 0; no
    ground truth gives NaN (AP is undefined).
    """
    flags = np.asarray(tp)
    if flags.ndim != 1:
        raise ValueError(
            f"tp must be a 1-D array of ranked true-positive flags; got shape {flags.shape}"
        )
    if flags.dtype != np.bool_:
        if flags.size and not np.isin(flags, (0, 1)).all():
            raise ValueError("tp must be bool (or 0/1) true-positive flags")
        flags = flags.astype(bool)
    if isinstance(num_gt, bool) or not isinstance(num_gt, (int, np.integer)) or num_gt < 0:
        raise ValueError(f"num_gt must be an integer >= 0; got {num_gt!r}")
    hits = int(flags.sum())
    if hits > num_gt:
        raise ValueError(
            f"tp has {hits} true positives but there are only num_gt={num_gt} ground truths"
        )
    if num_gt == 0:
        return float("nan")
    cum_tp = np.cumsum(flags, dtype=np.float64)
    recall = np.concatenate([[0.0], cum_tp / num_gt, [1.0]])
    precision = np.concatenate([[0.0], cum_tp / np.arange(1, flags.size + 1), [0.0]])
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    step = np.flatnonzero(recall[1:] != recall[:-1])
    return float(np.sum((recall[step + 1] - recall[step]) * precision[step + 1]))


# --- accumulation over frames ----------------------------------------------------------


class MapAPAccumulator:
    """Chamfer AP / mAP over many frames: ``add(pred, gt)`` per frame, then ``compute()``.

    Map elements of a class outside ``classes`` are ignored (e.g. CENTERLINE by default);
    elements of a class that is not a MapClass raise. Predictions without scores count as
    score 1.0; ground-truth scores are ignored. ``variants`` (``AP_VARIANTS``) are kept side
    by side from the same distances; ``compute(variant)`` reads one, the first by default.
    """

    def __init__(
        self,
        classes: Sequence[MapClass | int] = MAP_AP_CLASSES,
        thresholds: Sequence[float] = MAP_AP_THRESHOLDS_M,
        num_points: int = MAP_AP_NUM_POINTS,
        matching: str = "maptr",
        variants: Sequence[str] = AP_VARIANTS[:1],
    ) -> None:
        self.classes = _check_classes(classes)
        self.thresholds = tuple(float(t) for t in _check_thresholds(thresholds))
        self.num_points = _check_num_points(num_points)
        self.matching = _check_matching(matching)
        self.variants = _check_variants(variants)
        self.reset()

    def reset(self) -> None:
        """Forget every frame added so far."""
        self.num_frames = 0
        self._num_gt = {c: 0 for c in self.classes}
        self._scores: dict[MapClass, list[FloatArray]] = {c: [] for c in self.classes}
        self._tp: dict[tuple[str, MapClass], list[BoolArray]] = {
            (v, c): [] for v in self.variants for c in self.classes
        }

    def add(self, pred: VectorMap, gt: VectorMap) -> None:
        """Match one frame's predicted map against its ground-truth map and keep the result."""
        pred_pts, pred_cls, pred_scores = _check_map(pred, "pred")
        gt_pts, gt_cls, _ = _check_map(gt, "gt")
        max_thr = max(self.thresholds)
        for c in self.classes:
            pm, gm = pred_cls == int(c), gt_cls == int(c)
            scores = pred_scores[pm]
            p_res = resample_polylines(pred_pts[pm], self.num_points)
            g_res = resample_polylines(gt_pts[gm], self.num_points)
            dist = chamfer_distance_matrix(p_res, g_res, max_distance=max_thr)
            for variant in self.variants:
                scored = (
                    dist
                    if variant == "all-pairs"
                    else _outside_buffers_to_inf(dist, p_res, g_res, MAPTR_BUFFER_RADIUS_M)
                )
                tp = match_frame(scored, scores, self.thresholds, self.matching)
                self._tp[variant, c].append(tp)
            self._scores[c].append(scores)
            self._num_gt[c] += int(gm.sum())
        self.num_frames += 1

    @property
    def num_gt(self) -> dict[str, int]:
        """Ground-truth elements seen per class name."""
        return {c.name.lower(): n for c, n in self._num_gt.items()}

    @property
    def num_pred(self) -> dict[str, int]:
        """Predicted elements seen per class name."""
        return {c.name.lower(): int(sum(s.size for s in self._scores[c])) for c in self.classes}

    def compute(self, variant: str | None = None) -> dict[str, float]:
        """``AP_<class>@<t>``, ``AP_<class>`` (mean over thresholds), ``mAP@<t>`` and ``mAP``
        of one of ``variants`` (the first by default).

        A class with no ground truth has AP 0 and counts in the means for ``"maptr"``; for
        ``"all-pairs"`` it is NaN and left out of the mAP keys, which are NaN when no class
        has ground truth. Keys are listed by ``map_ap_keys``.
        """
        variant = self.variants[0] if variant is None else _check_variant(variant)
        if variant not in self.variants:
            kept = ", ".join(self.variants)
            raise ValueError(f"AP variant {variant!r} was not kept; this accumulator keeps {kept}")
        out: dict[str, float] = {}
        per_class = np.full((len(self.classes), len(self.thresholds)), np.nan)
        for i, c in enumerate(self.classes):
            scores = np.concatenate([np.zeros(0), *self._scores[c]])
            tp = np.concatenate([np.zeros((0, len(self.thresholds)), bool), *self._tp[variant, c]])
            ranked = tp[np.argsort(-scores, kind="stable")]
            for t in range(len(self.thresholds)):
                per_class[i, t] = average_precision(ranked[:, t], self._num_gt[c])
        if variant == "maptr":  # MapTR: a class without ground truth has AP 0 and counts
            per_class = np.nan_to_num(per_class, nan=0.0)
        counted = ~np.isnan(per_class[:, 0])
        for i, c in enumerate(self.classes):
            for t, threshold in enumerate(self.thresholds):
                out[map_ap_key(c, threshold)] = float(per_class[i, t])
            out[map_ap_key(c)] = float(per_class[i].mean())
        for t, threshold in enumerate(self.thresholds):
            out[map_ap_key(None, threshold)] = (
                float(per_class[counted, t].mean()) if counted.any() else float("nan")
            )
        out[map_ap_key(None)] = float(per_class[counted].mean()) if counted.any() else float("nan")
        return out


def map_ap_metrics(
    frames: Iterable[tuple[VectorMap, VectorMap]],
    *,
    classes: Sequence[MapClass | int] = MAP_AP_CLASSES,
    thresholds: Sequence[float] = MAP_AP_THRESHOLDS_M,
    num_points: int = MAP_AP_NUM_POINTS,
    matching: str = "maptr",
    variant: str = AP_VARIANTS[0],
) -> dict[str, float]:
    """Chamfer AP / mAP of (pred, gt) map pairs, one per frame: ``MapAPAccumulator`` in one call."""
    acc = MapAPAccumulator(classes, thresholds, num_points, matching, variants=(variant,))
    for pred, gt in frames:
        acc.add(pred, gt)
    return acc.compute()
