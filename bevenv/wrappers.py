"""The forecasting module (perception, then predictors) and the wrapper that runs it per step.

:class:`ForecastingModule` turns one bevenv observation into validated Forecasts: it cuts
the target set (every agent present now inside the perception range, the ego included),
runs the perception module when one is given, and hands each predictor exactly the inputs
it declares in ``requires``. :class:`ForecastingWrapper` runs it after every ``reset`` and
``step`` of a bevenv env and puts the Forecast and the per-stage timings in ``info``. The
module takes several predictors at once so an evaluation can run them on the same
observation (a paired comparison) while perception runs once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Mapping

import gymnasium as gym
import numpy as np

from .observation import agent_history, camera_frame, vector_map
from .perception import Perception, decoded_classes
from .predictor import INPUTS, Predictor, PredictionInputs, make_predictor, validate_forecast
from .types import AgentHistory, CameraFrame, Forecast, MapClass, VectorMap
from .world import WorldState

MAP_SOURCES = ("gt", "perception")
MAP_INPUTS = frozenset({"vector_map", "map_uncertainty"})


@dataclass(frozen=True)
class ModuleOutput:
    """One step of the forecasting module: a Forecast per predictor and what each stage cost."""

    forecasts: dict[str, Forecast]
    timings: dict[str, float]  # ms of the shared stages: encode, decode (0.0 when skipped)
    predict_ms: dict[str, float]  # ms of each predictor's predict call


def in_range_targets(history: AgentHistory, x_range: tuple[float, float], y_range: tuple[float, float]) -> np.ndarray:
    """Track ids present now inside the perception range ([lo, hi) on each axis), in history order."""
    x, y = history.xy[:, -1, 0], history.xy[:, -1, 1]
    inside = history.present & (x >= x_range[0]) & (x < x_range[1]) & (y >= y_range[0]) & (y < y_range[1])
    return history.track_ids[inside]


def check_map_classes(name: str, predictor: Predictor, perception) -> None:
    """Refuse a predictor whose needed map classes the perception decoder never produces."""
    produced = decoded_classes(perception)
    missing = set(predictor.map_classes) - produced if produced is not None else set()
    if missing:
        need = ", ".join(MapClass(c).name.lower() for c in sorted(missing))
        has = ", ".join(MapClass(c).name.lower() for c in sorted(produced))
        model = getattr(perception, "name", type(perception).__name__)
        raise ValueError(f"predictor {name!r} needs {need} map elements, but the map model {model!r} decodes only {has}; "
                         f"use a model that decodes them (e.g. checkpoints/maptrv2-cl.pt) or map_source='gt'")


def _map_view(vmap: VectorMap, uncertainty: bool, source: str, predictor: str) -> VectorMap:
    """The map as a predictor may see it: Laplace scales only when asked for.

    The GT map is exact, so a predictor that asks for uncertainty gets zero scales on it.
    """
    if not uncertainty:
        return replace(vmap, laplace_scale=None)
    if vmap.laplace_scale is not None:
        return vmap
    if source == "gt":
        return replace(vmap, laplace_scale=np.zeros_like(vmap.points))
    raise ValueError(f"predictor {predictor!r} requires map_uncertainty but the perception decoder gave no laplace_scale")


def history_cue(history: AgentHistory, world_state: WorldState, cue: str) -> np.ndarray:
    """(N,): a per-vehicle field of the world state ("signal", "braking") for each history
    row now (0 / False where the vehicle is absent)."""
    rows = world_state.index_of(history.track_ids)
    values = getattr(world_state, cue)
    return np.where(rows >= 0, values[np.maximum(rows, 0)], 0).astype(values.dtype)


class ForecastingModule:
    """Perception (when given) then each predictor, on one observation."""

    def __init__(
        self,
        predictors: Mapping[str, Predictor],
        perception: Perception | None = None,
        map_source: str = "gt",
        *,
        x_range: tuple[float, float],
        y_range: tuple[float, float],
        camera_names: tuple[str, ...],
        gt_map: bool = True,
    ):
        if map_source not in MAP_SOURCES:
            raise ValueError(f"map_source must be one of {list(MAP_SOURCES)}, got {map_source!r}")
        if map_source == "perception" and perception is None:
            raise ValueError("map_source='perception' needs a perception module")
        if perception is not None and not isinstance(perception, Perception):
            raise ValueError(f"perception must have reset(), encode(cameras, ego_pose) and decode(bev); got {type(perception).__name__}")
        for name, predictor in predictors.items():
            if not isinstance(predictor, Predictor):
                raise ValueError(f"predictor {name!r} is a {type(predictor).__name__}, not a bevenv Predictor")
            unknown = set(predictor.requires) - set(INPUTS)
            if unknown:
                raise ValueError(f"predictor {name!r} requires unknown inputs {sorted(unknown)}; accepted: {list(INPUTS)}")
            if "bev" in predictor.requires and perception is None:
                raise ValueError(f"predictor {name!r} requires BEV features, which need a perception module")
            if predictor.requires & MAP_INPUTS and map_source == "gt" and not gt_map:
                raise ValueError(f"predictor {name!r} requires a vector map but the env has gt_map=False and map_source='gt'")
            if predictor.requires & MAP_INPUTS and map_source == "perception":
                check_map_classes(name, predictor, perception)
        self.predictors = dict(predictors)
        self.perception = perception
        self.map_source = map_source
        self.x_range, self.y_range = tuple(x_range), tuple(y_range)
        self.camera_names = tuple(camera_names)
        self._needs_map = any(p.requires & MAP_INPUTS for p in self.predictors.values())
        self._needs_cameras = perception is not None or any("cameras" in p.requires for p in self.predictors.values())

    @classmethod
    def for_env(cls, env: gym.Env, predictors: Mapping[str, Predictor], perception: Perception | None = None,
                map_source: str = "gt") -> "ForecastingModule":
        """A module set up from a bevenv env's perception range, cameras and map option."""
        from .env import BevEnv

        base = env.unwrapped
        if not isinstance(base, BevEnv):
            raise ValueError(f"the forecasting module needs a bevenv env, got {type(base).__name__}")
        c = base.config
        return cls(predictors, perception, map_source, x_range=c.x_range, y_range=c.y_range,
                   camera_names=base.rig.names, gt_map=c.gt_map)

    def reset(self) -> None:
        for predictor in self.predictors.values():
            predictor.reset()
        if self.perception is not None:
            self.perception.reset()

    def __call__(self, obs: dict, world_state: WorldState | None = None) -> ModuleOutput:
        """Forecasts for one observation; ``world_state`` (the step's ``info["world_state"]``)
        is needed only by predictors that require the privileged ``signals``."""
        history = agent_history(obs)
        targets = in_range_targets(history, self.x_range, self.y_range)
        cameras = camera_frame(obs, self.camera_names) if self._needs_cameras else None
        bev, vmap, timings = self._perceive(obs, cameras)
        forecasts, predict_ms = {}, {}
        for name, predictor in self.predictors.items():
            inputs = self._inputs(name, predictor, history, targets, vmap, bev, cameras, world_state)
            start = time.perf_counter()
            forecast = predictor.predict(inputs)
            predict_ms[name] = (time.perf_counter() - start) * 1e3
            forecasts[name] = validate_forecast(forecast, name, targets)
        return ModuleOutput(forecasts, timings, predict_ms)

    def _perceive(self, obs: dict, cameras: CameraFrame | None) -> tuple[np.ndarray | None, VectorMap | None, dict[str, float]]:
        timings = {"encode": 0.0, "decode": 0.0}
        bev = None
        if self.perception is not None:
            start = time.perf_counter()
            bev = self.perception.encode(cameras, np.asarray(obs["ego_pose"]))
            timings["encode"] = (time.perf_counter() - start) * 1e3
        vmap = None
        if self._needs_map and self.map_source == "perception":
            start = time.perf_counter()
            vmap = self.perception.decode(bev)
            timings["decode"] = (time.perf_counter() - start) * 1e3
        elif self._needs_map:
            vmap = vector_map(obs)
        return bev, vmap, timings

    def _inputs(self, name: str, predictor: Predictor, history: AgentHistory, targets: np.ndarray,
                vmap: VectorMap | None, bev: np.ndarray | None, cameras: CameraFrame | None,
                world_state: WorldState | None) -> PredictionInputs:
        needs = predictor.requires
        if "signals" in needs and world_state is None:
            raise ValueError(f"predictor {name!r} requires the privileged signals: call the module with the step's world state")
        return PredictionInputs(
            history=history,
            target_ids=targets,
            vector_map=_map_view(vmap, "map_uncertainty" in needs, self.map_source, name) if needs & MAP_INPUTS else None,
            bev=bev if "bev" in needs else None,
            cameras=cameras if "cameras" in needs else None,
            signals=history_cue(history, world_state, "signal") if "signals" in needs else None,
            braking=history_cue(history, world_state, "braking") if "signals" in needs else None,
        )


class ForecastingWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Runs the forecasting module on every observation of a bevenv env.

    ``info["forecast"]`` is the validated Forecast for every agent present inside the
    perception range (it compares array by array, so ``info`` stays deterministic, as
    Gymnasium's checker demands). ``last_timings`` holds the last step's milliseconds: the
    env's stages (sim, history, map, render) and the module's (encode, decode, predict).
    ``map_source`` picks the map the predictor sees: the privileged GT map (an upper bound)
    or the perception module's decoded one.
    """

    def __init__(self, env: gym.Env, predictor: Predictor | str, perception: Perception | None = None,
                 map_source: str = "gt"):
        gym.utils.RecordConstructorArgs.__init__(self, predictor=predictor, perception=perception, map_source=map_source)
        gym.Wrapper.__init__(self, env)
        self.predictor = make_predictor(predictor) if isinstance(predictor, str) else predictor
        self.predictor_name = predictor if isinstance(predictor, str) else self.predictor.name  # named in errors
        self.module = ForecastingModule.for_env(env, {self.predictor_name: self.predictor}, perception, map_source)
        self.last_timings: dict[str, float] = {}

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.module.reset()
        return obs, self._with_forecast(obs, info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._with_forecast(obs, info)

    def _with_forecast(self, obs: dict, info: dict) -> dict:
        out = self.module(obs, WorldState.from_dict(info["world_state"]))
        name = self.predictor_name
        self.last_timings = {**self.env.unwrapped.last_timings, **out.timings, "predict": out.predict_ms[name]}
        return {**info, "forecast": out.forecasts[name]}
