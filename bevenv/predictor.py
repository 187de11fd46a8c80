"""The Predictor plug point: its inputs, its registry, and Forecast validation.

A predictor declares which inputs it needs (``requires``) and is handed exactly those in a
:class:`PredictionInputs`; everything else is None. Predictors are made by name from a
registry that code extends with :func:`register_predictor` and other packages extend
through the entry-point group ``bevenv.predictors`` (each entry point names a Predictor
subclass or a factory returning one).
"""

from __future__ import annotations

import abc
import warnings
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Callable, ClassVar

import numpy as np

from .types import FUTURE_STEPS, NUM_MODES, AgentHistory, CameraFrame, Forecast, VectorMap

INPUTS = ("history", "vector_map", "map_uncertainty", "bev", "cameras", "signals")
ENTRY_POINT_GROUP = "bevenv.predictors"
PROBABILITY_TOLERANCE = 1e-4


@dataclass(frozen=True)
class PredictionInputs:
    """What a predictor sees at one step, all in the ego frame at that step.

    ``history`` holds every observed agent (row 0 the ego) so predictors can model
    interactions; ``target_ids`` are the track ids to forecast, in the order expected back.
    """

    history: AgentHistory
    target_ids: np.ndarray
    vector_map: VectorMap | None = None  # with laplace_scale only if map_uncertainty is asked for
    bev: np.ndarray | None = None  # (C, H, W) BEV features from the perception module
    cameras: CameraFrame | None = None
    # Privileged, for oracles that bound what the lamps can tell (the "signals" input): what
    # each history row's lamps show now, read from the world state: the turn indicator
    # switched on (bevenv.signals codes) and whether its brake lights are on.
    signals: np.ndarray | None = None  # (N,) int8
    braking: np.ndarray | None = None  # (N,) bool


class Predictor(abc.ABC):
    """Base class: set ``name`` and ``requires``, implement ``predict``.

    ``map_classes``: the vector-map classes (MapClass values) the predictor cannot work
    without; a map source that never produces one of them is refused up front rather
    than letting the predictor quietly degrade.
    """

    name: ClassVar[str] = "predictor"
    requires: ClassVar[frozenset[str]] = frozenset({"history"})
    map_classes: ClassVar[frozenset[int]] = frozenset()

    def reset(self) -> None:
        """Called at the start of every episode; stateless predictors need nothing."""

    @abc.abstractmethod
    def predict(self, inputs: PredictionInputs) -> Forecast:
        """Forecast NUM_MODES trajectories of FUTURE_STEPS steps for ``inputs.target_ids``."""


class ForecastError(ValueError):
    """A predictor returned a Forecast that breaks the contract."""


def validate_forecast(forecast: Forecast, predictor: str, target_ids: np.ndarray,
                      num_modes: int = NUM_MODES, future_steps: int = FUTURE_STEPS) -> Forecast:
    """Check shapes, finiteness, probabilities and ids; raise ForecastError naming the fault."""
    def fail(fault: str):
        raise ForecastError(f"predictor {predictor!r} returned a bad Forecast: {fault}")

    if not isinstance(forecast, Forecast):
        fail(f"expected a bevenv.types.Forecast, got {type(forecast).__name__}")
    n = len(target_ids)
    traj, prob, ids = np.asarray(forecast.trajectories), np.asarray(forecast.probabilities), np.asarray(forecast.track_ids)
    if traj.shape != (n, num_modes, future_steps, 2):
        fail(f"trajectories have shape {traj.shape}, expected {(n, num_modes, future_steps, 2)} (agents, modes, steps, xy)")
    if prob.shape != (n, num_modes):
        fail(f"probabilities have shape {prob.shape}, expected {(n, num_modes)}")
    if ids.shape != (n,) or not np.array_equal(ids, target_ids):
        fail(f"track_ids {ids.tolist()} do not match the agents asked for {np.asarray(target_ids).tolist()}")
    if not np.isfinite(traj).all():
        fail(f"trajectories hold {int((~np.isfinite(traj)).sum())} non-finite values")
    if not np.isfinite(prob).all() or (prob < 0).any():
        fail("probabilities must be finite and >= 0")
    sums = prob.sum(axis=1)
    bad = np.flatnonzero(np.abs(sums - 1.0) > PROBABILITY_TOLERANCE)
    if len(bad):
        fail(f"probabilities of agents {ids[bad].tolist()} sum to {sums[bad].round(6).tolist()}, not 1 (tolerance {PROBABILITY_TOLERANCE})")
    return forecast


# ---------------------------------------------------------------------- registry
_REGISTRY: dict[str, Callable[..., Predictor]] = {}
_entry_points_loaded = False


def register_predictor(name: str, factory: Callable[..., Predictor] | None = None):
    """Register a predictor class or factory under ``name``; usable as a decorator."""
    def add(f):
        if name in _REGISTRY and _REGISTRY[name] is not f:
            raise ValueError(f"a predictor named {name!r} is already registered")
        _REGISTRY[name] = f
        return f

    return add(factory) if factory is not None else add


def _load_entry_points() -> None:
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in _REGISTRY:
            continue
        try:
            _REGISTRY[ep.name] = ep.load()
        except Exception as err:  # one broken plug-in must not take every other predictor down
            dist = f"{ep.dist.name} {ep.dist.version}" if ep.dist is not None else "an unknown distribution"
            warnings.warn(f"skipping predictor entry point {ep.name!r} = {ep.value!r} of {dist}: "
                          f"{type(err).__name__}: {err}", stacklevel=2)


def available_predictors() -> list[str]:
    from . import agents  # noqa: F401  (registers the built-in predictors)

    _load_entry_points()
    return sorted(_REGISTRY)


def make_predictor(name: str, **kwargs) -> Predictor:
    """A predictor by registry name; ``"name:ARG"`` passes ARG as the factory's first argument
    (e.g. ``"hivt:checkpoints/hivt-bev-maptr.pt"``, a checkpoint), so command lines can name one."""
    names = available_predictors()
    name, _, arg = name.partition(":")
    if name not in _REGISTRY:
        raise ValueError(f"unknown predictor {name!r}; available: {', '.join(names)}")
    try:
        predictor = _REGISTRY[name](arg, **kwargs) if arg else _REGISTRY[name](**kwargs)
    except TypeError as err:
        raise ValueError(f"predictor {name!r} does not take {'argument ' + repr(arg) if arg else 'these arguments'}: {err}") from None
    if not isinstance(predictor, Predictor):
        raise ValueError(f"predictor factory {name!r} returned {type(predictor).__name__}, not a bevenv Predictor")
    unknown = set(predictor.requires) - set(INPUTS)
    if unknown:
        raise ValueError(f"predictor {name!r} requires unknown inputs {sorted(unknown)}; accepted: {list(INPUTS)}")
    return predictor
