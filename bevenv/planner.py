"""The Planner plug point, the action set it plans over, and the planner registry.

A planner is set up once per env with :class:`ActionSpec` (what the ego's actions do),
then per episode ``reset()`` and per step ``act(observation, forecast) -> action``.
``observation`` is the bevenv observation dict, optionally with a ``"route"`` entry from
:func:`bevenv.agents.planners.route.route_observation`; ``forecast`` is a
:class:`bevenv.types.Forecast` in the current ego frame (or None when none is available).
Planners are made by name from a registry (:func:`make_planner`) that code extends with
:func:`register_planner` and other packages through the entry-point group
``bevenv.planners``.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, Callable, ClassVar

import numpy as np

from .types import Forecast

ENTRY_POINT_GROUP = "bevenv.planners"


@dataclass(frozen=True)
class ActionSpec:
    """What the ego's action space means, read from highway-env's action type.

    ``kind`` is "discrete" (DiscreteMetaAction: ``actions`` maps index -> meta-action label,
    ``target_speeds`` the cruise-control set points), "continuous" (ContinuousAction:
    ``longitudinal`` / ``lateral`` say which of acceleration and steering the action holds,
    in that order, each normalised to [-1, 1] over its range) or "trajectory"
    (``BevEnv(action="trajectory")``: an ego-frame trajectory, :mod:`bevenv.control`).
    """

    kind: str
    actions: dict[int, str] = field(default_factory=dict)
    target_speeds: tuple[float, ...] = ()
    longitudinal: bool = True
    lateral: bool = True
    acceleration_range: tuple[float, float] = (-5.0, 5.0)
    steering_range: tuple[float, float] = (-np.pi / 4, np.pi / 4)
    speed_range: tuple[float, float] = (0.0, 40.0)

    @classmethod
    def from_env(cls, env) -> "ActionSpec":
        """Read the action type of a bevenv env (or anything whose ``unwrapped.simulator`` is highway-env)."""
        config = getattr(env.unwrapped, "config", None)
        if getattr(config, "action", None) == "trajectory":
            return cls("trajectory")
        sim = getattr(env.unwrapped, "simulator", env.unwrapped)
        action_type = sim.action_type
        actions = getattr(action_type, "actions", None)
        if actions is not None:
            return cls("discrete", actions=dict(actions), target_speeds=tuple(float(v) for v in action_type.target_speeds))
        return cls(
            "continuous",
            longitudinal=bool(getattr(action_type, "longitudinal", True)),
            lateral=bool(getattr(action_type, "lateral", True)),
            acceleration_range=tuple(float(v) for v in getattr(action_type, "acceleration_range", (-5.0, 5.0))),
            steering_range=tuple(float(v) for v in getattr(action_type, "steering_range", (-np.pi / 4, np.pi / 4))),
            speed_range=tuple(float(v) for v in (getattr(action_type, "speed_range", None) or (0.0, 40.0))),
        )

    def index(self, label: str) -> int | None:
        for i, name in self.actions.items():
            if name == label:
                return i
        return None

    def idle(self):
        """The do-nothing action: IDLE, or zero acceleration and steering (trajectories have none:
        a trajectory planner always plans)."""
        if self.kind == "trajectory":
            raise ValueError("a trajectory action space has no idle action; return a planned trajectory")
        if self.kind == "discrete":
            return self.index("IDLE")
        return np.zeros(int(self.longitudinal) + int(self.lateral), np.float32)


class Planner(abc.ABC):
    """Base class: set ``name``; implement ``act``. ``setup`` is called once per env."""

    name: ClassVar[str] = "planner"
    #: True for privileged planners that hand the ego to highway-env's own driver: the runner
    #: builds their env with ``ego="autopilot"`` and the action they return is ignored.
    autopilot: ClassVar[bool] = False
    #: False for planners that ignore forecasts (the runner then runs no predictor for them).
    uses_forecasts: ClassVar[bool] = True
    #: The ``BevEnv(action=...)`` the planner's actions are for ("trajectory" for trajectory
    #: planners); None keeps the env's configured action space.
    action_mode: ClassVar[str | None] = None

    spec: ActionSpec | None = None

    def setup(self, spec: ActionSpec) -> None:
        self.spec = spec

    def reset(self) -> None:
        """Called at the start of every episode."""

    @abc.abstractmethod
    def act(self, observation: dict, forecast: Forecast | None) -> Any:
        """The action for this step."""


# ---------------------------------------------------------------------- registry
_REGISTRY: dict[str, Callable[..., Planner]] = {}
_entry_points_loaded = False


def register_planner(name: str, factory: Callable[..., Planner] | None = None):
    """Register a planner class or factory under ``name``; usable as a decorator."""
    def add(f):
        if name in _REGISTRY and _REGISTRY[name] is not f:
            raise ValueError(f"a planner named {name!r} is already registered")
        _REGISTRY[name] = f
        return f

    return add(factory) if factory is not None else add


def available_planners() -> list[str]:
    from .agents import planners  # noqa: F401  (registers the built-in planners)

    global _entry_points_loaded
    if not _entry_points_loaded:
        _entry_points_loaded = True
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            _REGISTRY.setdefault(ep.name, ep.load())
    return sorted(_REGISTRY)


def make_planner(name: str, **kwargs) -> Planner:
    names = available_planners()
    if name not in _REGISTRY:
        raise ValueError(f"unknown planner {name!r}; available: {', '.join(names)}")
    planner = _REGISTRY[name](**kwargs)
    if not isinstance(planner, Planner):
        raise ValueError(f"planner factory {name!r} returned {type(planner).__name__}, not a bevenv Planner")
    return planner
