"""The closed-loop evaluation runner behind ``bevenv eval --closed-loop``.

Every episode is one (scenario, seed, planner, predictor, latency) rollout in which the
planner really drives the ego, so rollouts differ between planners and predictors: they are
paired by seed (the same initial traffic), not by trajectory. Each step the forecasting
module runs on the observation, the :class:`~bevenv.agents.planners.LatencyBuffer` releases
forecasts once the stack's latency has passed in simulated time (``none``, ``measured`` or
a fixed number of ms), and the planner acts on the newest released forecast moved into the
current ego frame. The reference planner (highway-env's IDM/MOBIL taking the ego's place,
``planner="reference"``) runs once per scenario and seed first; its progress normalises
everyone's ``progress`` metric on that seed.

Results go to ``results.jsonl`` (one record per episode, appended, flushed and fsynced, via
the open-loop runner's file functions); a run started again on the same folder runs only
the missing episodes. The summary (mean and 95% Student-t interval over episodes, as
:mod:`bevenv.eval.summary`) goes to stdout, ``summary.json`` and ``summary.csv``. With
``traces=True`` each episode's arrays (``EpisodeTrace``) are also saved under ``traces/``.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import time
import warnings
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Mapping, Sequence

import cv2
import numpy as np

from ..agents.planners import ActionSpec, LatencyBuffer, Planner, RouteProvider, make_planner, parse_latency
from ..argtypes import comma_list
from ..env import BevEnv
from ..predictor import Predictor
from ..replay import AGENT_MODES, LOG_PLANNER
from ..types import Forecast
from ..world import WorldState
from ..wrappers import ForecastingModule
from .metrics.closed_loop import METRICS, STATISTICS, EpisodeTrace, box_corners, closed_loop_metrics, episode_collisions
from ..atomic import write_json_atomic
from .backend import Backend, Job, Progress, as_backend
from .output import OutputLock
from .provenance import component_fingerprint, producer, refuse_or_drop_stale
from .runner import (EPISODE_RESOURCES, RESULTS_FILE, _rewrite, append_records, check_run, check_stack, checkpoint_files,
                     describe_episode, load_perception, read_records, resolve_named, resolve_map_source, resolve_predictors,
                     stack_label)
from .stats import PairedDifference, paired_difference  # noqa: F401  (closed_loop.paired_difference, as documented)
from .summary import CI_METHOD, _json_value, mean_ci95, write_rows_csv

NO_PREDICTOR = "none"  # the planner drives without forecasts (a control: what forecasts buy)
REFERENCE = "reference"
REFERENCE_PREDICTOR = "-"
DEFAULT_LATENCIES = ("none",)
TABLE_COLUMNS = ("score", "collision", "at_fault_collision", "progress", "ttc_within_bound", "comfortable",
                 "drivable_area_compliance", "speed_limit_compliance", "forecast_age_steps", "forecast_ms")
OFF_ROAD_WINDOW_M, OFF_ROAD_RESOLUTION = 14.0, 0.1


# ---------------------------------------------------------------------- per-step trace
def lane_contains(lane, position: np.ndarray) -> bool:
    """Whether the point lies on the lane's surface: within its width and between its ends.

    highway-env's ``on_lane`` also counts a vehicle length beyond either end, so at every
    joint of two consecutive lanes a point is "on" both: no junction at all."""
    s, lateral = (float(v) for v in lane.local_coordinates(position))
    return 0.0 <= s <= float(lane.length) and abs(lateral) <= float(lane.width_at(s)) / 2


def roads_under(lanes: list[tuple[tuple, object]], position: np.ndarray) -> set[tuple]:
    """The roads (start, end node) whose lanes the point lies on; two or more: a junction
    (lanes of different roads overlapping, where the ego crosses or merges into traffic)."""
    return {key[:2] for key, lane in lanes if lane_contains(lane, position)}


class EgoTracer:
    """Reads, each step, what the closed-loop metrics need from the env into arrays.

    The world state gives every vehicle's pose, speed and size; the road network gives the
    ego's lane (id, arc length, straddling), junctions, the lane speed limit and the
    progress increment; the drivable raster gives each box corner's distance off the road.
    """

    def __init__(self, env: BevEnv):
        self.env = env
        self._states: list[WorldState] = []
        self._rows: list[dict] = []
        self._lane_codes: dict[tuple, int] = {}
        sim = env.simulator
        self._lanes = [((a, b, i), lane) for a, bs in sim.road.network.graph.items() for b, ls in bs.items() for i, lane in enumerate(ls)]
        self._objects = [(np.array(o.position, np.float64), float(o.heading), (float(o.LENGTH), float(o.WIDTH)))
                         for o in sim.road.objects]

    def record(self, info: dict) -> None:
        state = WorldState.from_dict(info["world_state"])
        self._states.append(state)
        sim = self.env.simulator
        ego = sim.vehicle
        pos, heading = np.array(ego.position, np.float64), float(ego.heading)  # a copy: highway-env moves it in place
        key = tuple(ego.lane_index)
        lane = ego.lane
        s, lat = (float(v) for v in lane.local_coordinates(pos))
        width = float(lane.width_at(s))
        dh = heading - float(lane.heading_at(s))
        length, ego_width = (float(v) for v in state.size[0])
        reach = abs(lat) + ego_width / 2 * abs(math.cos(dh)) + length / 2 * abs(math.sin(dh))
        edges = roads_under(self._lanes, pos)
        # Past the end of a road that leads nowhere the ego has left the map, not the road.
        off_map = s > lane.length and not sim.road.network.graph.get(key[1])
        progress = 0.0
        if self._rows:
            progress = s - float(lane.local_coordinates(self._rows[-1]["pos"])[0])
        limit = getattr(lane, "speed_limit", None)
        self._rows.append({
            "pos": pos, "lane": self._lane_codes.setdefault(key, len(self._lane_codes)), "s": s,
            "multi_lane": reach > width / 2, "junction": len(edges) >= 2, "progress": progress,
            "limit": float(limit) if limit is not None else math.nan,
            "off_road": np.zeros(4) if off_map else self._corner_off_road(pos, heading, length, ego_width),
        })

    def _corner_off_road(self, pos: np.ndarray, heading: float, length: float, width: float) -> np.ndarray:
        """Each box corner's distance (m) from the GT map's road surface (the union of the lane
        surfaces, :meth:`RoadGeometry.drivable_window`), through a distance transform of a
        window around the ego."""
        corners = box_corners(pos, heading, length, width)
        n = int(round(OFF_ROAD_WINDOW_M / OFF_ROAD_RESOLUTION))
        origin = pos - OFF_ROAD_WINDOW_M / 2
        road = self.env.geometry.drivable_window(origin, (n, n), OFF_ROAD_RESOLUTION)
        if road.all():
            return np.zeros(4)
        dist = cv2.distanceTransform((road == 0).astype(np.uint8), cv2.DIST_L2, 5) * OFF_ROAD_RESOLUTION
        px = np.clip(np.rint((corners - origin) / OFF_ROAD_RESOLUTION).astype(np.int64), 0, n - 1)
        return dist[px[:, 1], px[:, 0]].astype(np.float64)

    def trace(self) -> EpisodeTrace:
        states, rows = self._states, self._rows
        t = len(states)
        ids = np.unique(np.concatenate([s.track_ids[1:] for s in states] + [np.zeros(0, np.int64)]))
        n_veh, n_obj = len(ids), len(self._objects)
        xy = np.zeros((t, n_veh + n_obj, 2))
        heading = np.zeros((t, n_veh + n_obj))
        speed = np.zeros((t, n_veh + n_obj))
        present = np.zeros((t, n_veh + n_obj), bool)
        crashed = np.zeros((t, n_veh + n_obj), bool)
        size = np.tile([5.0, 2.0], (n_veh + n_obj, 1))
        for k, s in enumerate(states):
            cols = np.searchsorted(ids, s.track_ids[1:])
            xy[k, cols], heading[k, cols] = s.xy[1:], s.heading[1:]
            speed[k, cols] = np.linalg.norm(s.velocity[1:], axis=1)
            present[k, cols] = True
            crashed[k, cols] = s.crashed[1:]
            size[cols] = s.size[1:]
        for j, (p, h, sz) in enumerate(self._objects):
            xy[:, n_veh + j], heading[:, n_veh + j], present[:, n_veh + j] = p, h, True
            size[n_veh + j] = sz
        return EpisodeTrace(
            ego_xy=np.array([s.xy[0] for s in states]), ego_heading=np.array([s.heading[0] for s in states]),
            ego_speed=np.array([np.linalg.norm(s.velocity[0]) for s in states]), ego_size=np.asarray(states[0].size[0], np.float64),
            others_xy=xy, others_heading=heading, others_speed=speed, others_size=size, others_present=present,
            others_kind=np.r_[np.zeros(n_veh, np.int64), np.ones(n_obj, np.int64)],
            ego_multi_lane=np.array([r["multi_lane"] for r in rows]), ego_in_junction=np.array([r["junction"] for r in rows]),
            corner_off_road=np.array([r["off_road"] for r in rows]).reshape(t, 4),
            lane_id=np.array([r["lane"] for r in rows], np.int64), lane_s=np.array([r["s"] for r in rows]),
            progress=np.array([r["progress"] for r in rows]), speed_limit=np.array([r["limit"] for r in rows]),
            ego_crashed=np.array([bool(s.crashed[0]) for s in states]), others_crashed=crashed,
        )

    def track_ids(self) -> np.ndarray:
        """Track id of each vehicle column of :meth:`trace` (static objects are -1)."""
        ids = np.unique(np.concatenate([s.track_ids[1:] for s in self._states] + [np.zeros(0, np.int64)]))
        return np.r_[ids, np.full(len(self._objects), -1, np.int64)]


# ---------------------------------------------------------------------- one episode
def closed_loop_label(predictor: str, perception=None, map_source: str = "gt") -> str:
    """Records' name of a predictor; "no forecasts" and the reference have no perception."""
    if predictor in (NO_PREDICTOR, REFERENCE_PREDICTOR):
        return predictor
    return stack_label(predictor, perception, map_source)


@dataclass(frozen=True)
class ClosedLoopTask:
    scenario: str
    episode: int
    seed: int
    planner: str
    predictor: str  # a registry name, NO_PREDICTOR, or REFERENCE_PREDICTOR for the reference
    latency: str  # parse_latency label
    max_steps: int
    env_kwargs: dict = field(default_factory=dict)
    reference_progress_m: float | None = None
    sequential: bool = False
    traces_dir: str | None = None
    perception: object = None  # a checkpoint path (loaded once per process) or a Perception
    map_source: str = "gt"
    agents: str = "reactive"  # bevenv.replay.AGENT_MODES: IDM/MOBIL traffic, or the reference's log replayed

    @property
    def label(self) -> str:
        """The predictor as records name it: with a perception module, ``name@perception``."""
        return closed_loop_label(self.predictor, self.perception, self.map_source)


@dataclass
class StepView:
    """One closed-loop decision (for videos and callbacks): the observation the planner saw."""

    step: int
    obs: dict
    forecast: Forecast | None  # what the planner used, in the current ego frame
    plan: object | None  # the planner's last_plan, when it keeps one
    action: object
    age: int | None  # steps since the forecast's observation
    info: dict


def closed_loop_rollout(env: BevEnv, planner: Planner, module: ForecastingModule | None, predictor: str | None,
                        buffer: LatencyBuffer, seed: int, max_steps: int, on_step=None) -> tuple[EgoTracer, dict]:
    """Drive one episode; returns the tracer and per-episode bookkeeping (timings, ages, end)."""
    tracer_timings: dict[str, list[float]] = {}
    ages, latencies = [], []
    routes = RouteProvider()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs, info = env.reset(seed=seed)
        tracer = EgoTracer(env)
        planner.setup(ActionSpec.from_env(env))
        planner.reset()
        buffer.reset()
        if module is not None:
            module.reset()
        tracer.record(info)
        end, steps = "steps", 0
        while steps < max_steps:
            stage = dict(env.last_timings)
            forecast = None
            if module is not None:
                if buffer.ready(steps):
                    out = module(obs)
                    ms = out.timings["encode"] + out.timings["decode"] + out.predict_ms[predictor]
                    buffer.push(steps, out.forecasts[predictor], obs["ego_pose"], ms)
                    stage.update(encode=out.timings["encode"], decode=out.timings["decode"], predict=out.predict_ms[predictor])
                    stage["forecast"] = ms
                    latencies.append(ms)
                forecast = buffer.latest(steps, obs["ego_pose"])
                if buffer.last_age is not None:
                    ages.append(buffer.last_age)
            start = time.perf_counter()
            planner_obs = {**obs, "route": routes(env)} if not planner.autopilot else obs
            stage["route"] = (time.perf_counter() - start) * 1e3
            start = time.perf_counter()
            action = planner.act(planner_obs, forecast)
            stage["plan"] = (time.perf_counter() - start) * 1e3
            for k, v in stage.items():
                tracer_timings.setdefault(k, []).append(v)
            if on_step is not None:  # the scene the planner decided on, with what it used
                on_step(StepView(steps, obs, forecast, getattr(planner, "last_plan", None), action, buffer.last_age, info))
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            tracer.record(info)
            if terminated or truncated:
                end = "crashed" if info.get("crashed") else ("truncated" if truncated else "terminated")
                break
    book = {
        "steps": steps, "end": end,
        "timings_ms": {k: float(np.median(v)) for k, v in tracer_timings.items()},
        "forecast_age_steps": float(np.mean(ages)) if ages else math.nan,
        "forecast_ms_mean": float(np.mean(latencies)) if latencies else math.nan,
    }
    return tracer, book


def trace_file_name(task: ClosedLoopTask) -> str:
    """The episode's trace file: its fields joined by ``_``, every run of characters other than
    letters, digits, ``.``, ``_`` and ``-`` replaced by ``-`` (a predictor spec may name a checkpoint
    path, whose ``/`` made the name a missing folder and lost the episode)."""
    fields_ = (task.scenario, task.seed, task.planner, task.predictor, task.latency, task.agents)
    return "_".join(re.sub(r"[^A-Za-z0-9._-]+", "-", str(f)) for f in fields_) + ".npz"


def make_env(task: ClosedLoopTask, planner: Planner, render_mode: str | None = None) -> BevEnv:
    kwargs = dict(task.env_kwargs)
    kwargs["ego"] = "autopilot" if planner.autopilot else "agent"
    kwargs["agents"] = task.agents
    if planner.action_mode is not None:
        kwargs["action"] = planner.action_mode
    return BevEnv(task.scenario, render_mode=render_mode, **kwargs)


def run_closed_loop_episode(task: ClosedLoopTask, predictors: Mapping[str, Predictor], planners: Mapping[str, Planner] | None = None) -> dict:
    """Roll one closed-loop episode out and score it; returns its record."""
    planner = (planners or {}).get(task.planner) or make_planner(task.planner)
    env = make_env(task, planner)
    module = None
    if planner.uses_forecasts and task.predictor not in (NO_PREDICTOR, REFERENCE_PREDICTOR):
        module = ForecastingModule.for_env(env, {task.predictor: predictors[task.predictor]},
                                           load_perception(task.perception), task.map_source)
    buffer = LatencyBuffer(task.latency, sequential=task.sequential)
    tracer, book = closed_loop_rollout(env, planner, module, task.predictor, buffer, task.seed, task.max_steps)
    env.close()
    trace = tracer.trace()
    reference = task.reference_progress_m
    metrics = closed_loop_metrics(trace, reference)
    if task.planner == REFERENCE and reference is None:  # the reference is its own yardstick
        metrics = closed_loop_metrics(trace, metrics["progress_m"])
    collisions = episode_collisions(trace)
    ids = tracer.track_ids()
    if task.traces_dir:
        Path(task.traces_dir).mkdir(parents=True, exist_ok=True)
        trace.save(Path(task.traces_dir) / trace_file_name(task))
    metrics = {k: _json_value(float(v)) for k, v in metrics.items()}
    metrics["forecast_age_steps"] = _json_value(book["forecast_age_steps"])
    metrics["forecast_ms"] = _json_value(book["forecast_ms_mean"])
    return {
        "kind": "closed_loop", "scenario": task.scenario, "episode": task.episode, "seed": task.seed,
        "planner": task.planner, "predictor": task.label, "latency": task.latency, "agents": task.agents,
        # non-reactive agents replay the log: the reference's rollout of this seed among reactive agents
        "agents_log": {"planner": LOG_PLANNER, "agents": "reactive"} if task.agents == "non_reactive" else None,
        "perception": None if task.perception is None or task.label == task.predictor else
        (str(task.perception) if isinstance(task.perception, (str, Path)) else task.label.split("@", 1)[1]),
        "map_source": task.map_source if task.label != task.predictor else "gt",
        "steps": book["steps"], "end": book["end"], "max_steps": task.max_steps, "env_kwargs": task.env_kwargs,
        "sequential": task.sequential, "reference_progress_m": reference, "n_samples": 1,
        "metrics": metrics,
        "collisions": [{"step": c.step, "track": int(ids[c.track]), "type": c.type.name, "at_fault": c.at_fault} for c in collisions],
        "timings_ms": book["timings_ms"],
    }


# ---------------------------------------------------------------------- results file
CLOSED_LOOP_KEYS = ("kind", "scenario", "seed", "planner", "predictor", "latency", "max_steps", "env_kwargs", "metrics")


def record_agents(record: dict) -> str:
    """The record's agent mode (records from before the mode existed are reactive)."""
    return record.get("agents", "reactive")


def episode_key(record: dict) -> tuple:
    return record["scenario"], record["seed"], record["planner"], record["predictor"], record["latency"], record_agents(record)


def producer_label(record: dict) -> str:
    """What a closed-loop record's producer fingerprint is kept under: planner and predictor."""
    return f"{record.get('planner')}/{record.get('predictor')}"


def load_closed_loop_records(path: Path, max_steps: int, env_kwargs: dict, sequential: bool,
                             producers: dict[str, dict] | None = None, overwrite: bool = False) -> list[dict]:
    """Complete records on disk (first copy of each episode) from this run's producers
    (another producer's are refused, or dropped with ``overwrite``); the file is rewritten
    without the rest."""
    records, torn = read_records(path)
    if any(isinstance(r, dict) and "scenario" in r and r.get("kind") != "closed_loop" for r in records):
        raise ValueError(f"{path} holds open-loop records; give the closed-loop run its own output folder")
    records, _ = read_records(path, CLOSED_LOOP_KEYS)
    first: dict[tuple, dict] = {}
    for r in records:
        first.setdefault(episode_key(r), r)
    kept = refuse_or_drop_stale(list(first.values()), producers or {}, path, overwrite, producer_label)
    for r in kept:
        if r["max_steps"] != max_steps or r["env_kwargs"] != env_kwargs or r.get("sequential", False) != sequential:
            raise ValueError(
                f"{path} holds episodes run with steps={r['max_steps']}, env_kwargs={r['env_kwargs']}, "
                f"sequential={r.get('sequential', False)}; this run asks for steps={max_steps}, env_kwargs={env_kwargs}, "
                f"sequential={sequential}: use another output folder")
    if torn or len(kept) != len(records):
        _rewrite(path, kept)
    return kept


# ---------------------------------------------------------------------- summary
@dataclass(frozen=True)
class ClosedLoopRow:
    scenario: str
    planner: str
    predictor: str
    latency: str
    agents: str  # reactive or non_reactive
    metric: str  # a closed-loop metric or statistic, or "<stage>_ms" for a timing median
    mean: float
    ci95: float  # half-width; NaN with one episode
    n_episodes: int


def _group_key(r: dict) -> tuple:
    return r["scenario"], r["planner"], r["predictor"], r["latency"], record_agents(r)


def summarize_closed_loop(records: list[dict]) -> list[ClosedLoopRow]:
    """One row per scenario x planner x predictor x latency x agents x metric (then timings), episodes as units."""
    groups: dict[tuple, list[dict]] = {}
    order = lambda r: (r["scenario"], record_agents(r) != "reactive", r["planner"] != REFERENCE, r["planner"], r["predictor"],
                       r["latency"], r["seed"])
    for r in sorted(records, key=order):
        groups.setdefault(_group_key(r), []).append(r)
    rows = []
    for key, group in groups.items():
        for name in (*METRICS, *STATISTICS, "forecast_age_steps", "forecast_ms"):
            values = [r["metrics"].get(name) for r in group]
            values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
            mean, ci = mean_ci95(values)
            rows.append(ClosedLoopRow(*key, name, mean, ci, len(values)))
        stages = list(dict.fromkeys(s for r in group for s in r["timings_ms"]))
        for stage in stages:
            mean, ci = mean_ci95(r["timings_ms"][stage] for r in group if stage in r["timings_ms"])
            rows.append(ClosedLoopRow(*key, stage + "_ms", mean, ci, len(group)))
    return rows


def _cell(row: ClosedLoopRow | None, digits: int = 2) -> str:
    if row is None or row.n_episodes == 0 or math.isnan(row.mean):
        return "-"
    if math.isnan(row.ci95):
        return f"{row.mean:.{digits}f}"
    return f"{row.mean:.{digits}f}±{row.ci95:.{digits}f}"


_HEADS = {"score": "score", "collision": "collision", "at_fault_collision": "at-fault", "progress": "progress",
          "ttc_within_bound": "TTC ok", "comfortable": "comfort", "drivable_area_compliance": "drivable",
          "speed_limit_compliance": "speed lim", "forecast_age_steps": "age", "forecast_ms": "fcst ms",
          "making_progress": "moving", "driving_direction_compliance": "direction"}


def format_closed_loop_table(rows: list[ClosedLoopRow], columns: Sequence[str] = TABLE_COLUMNS) -> str:
    """One line per scenario x planner x predictor x latency x agents: mean ± 95% CI over episodes.

    ``collision`` and ``at-fault`` are rates (share of episodes); ``age`` the mean staleness
    of the forecasts the planner used (steps of 0.1 s); ``fcst ms`` the forecasting stack's
    mean latency per step.
    """
    cells: dict[tuple, dict[str, ClosedLoopRow]] = {}
    for r in rows:
        cells.setdefault((r.scenario, r.planner, r.predictor, r.latency, r.agents), {})[r.metric] = r
    head = ["scenario", "planner", "predictor", "latency", "agents", "eps", *(_HEADS.get(c, c) for c in columns)]
    body = []
    for key, by_metric in cells.items():
        eps = max((r.n_episodes for r in by_metric.values() if r.metric == "score" or r.metric == "collision"), default=0)
        body.append([*key, str(eps), *(_cell(by_metric.get(c), 1 if c == "forecast_ms" else 2) for c in columns)])
    widths = [max(len(line[i]) for line in [head, *body]) for i in range(len(head))]
    fmt = lambda line: "  ".join(c.ljust(w) if i < 5 else c.rjust(w) for i, (c, w) in enumerate(zip(line, widths)))
    return "\n".join([fmt(head), "-" * len(fmt(head)), *map(fmt, body),
                      f"({CI_METHOD}; collision and at-fault are episode rates; age in 0.1 s steps)"])


def write_closed_loop_summary(rows: list[ClosedLoopRow], out_dir: Path) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, csv_path = out_dir / "summary.json", out_dir / "summary.csv"
    payload = {"ci": CI_METHOD, "kind": "closed_loop", "rows": [{k: _json_value(v) for k, v in asdict(r).items()} for r in rows]}
    write_json_atomic(json_path, payload)
    write_rows_csv(csv_path, ClosedLoopRow, rows)
    return json_path, csv_path


# ---------------------------------------------------------------------- the run
@dataclass(frozen=True)
class ClosedLoopResult:
    records: list[dict]
    summary: list[ClosedLoopRow]
    out_dir: Path


def _episode_in_worker(task: ClosedLoopTask, shared: Mapping) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_closed_loop_episode(task, shared["predictors"], shared["planners"])


def describe_closed_loop_episode(task: ClosedLoopTask) -> str:
    """How a failed episode is reported: the episode and seed, and which stack drove it."""
    return f"{describe_episode(task)} {task.planner}/{task.label}/{task.latency}/{task.agents}"


def check_agent_modes(agents: Sequence[str], env_kwargs: Mapping) -> list[str]:
    """The agent modes of a run, each one of AGENT_MODES, or a ValueError."""
    if "agents" in env_kwargs:
        raise ValueError("the agent mode is a run option (agents=..., --agents), not an env_kwargs entry")
    modes = list(dict.fromkeys(agents))
    bad = [a for a in modes if a not in AGENT_MODES]
    if bad or not modes:
        raise ValueError(f"agents must be a non-empty list of {list(AGENT_MODES)}, got {list(agents)!r}")
    return modes


def _resolve_planners(planners: Sequence[str | Planner]) -> dict[str, Planner]:
    out = resolve_named(planners, make_planner, "planner")
    if REFERENCE in out and out[REFERENCE].uses_forecasts:
        raise ValueError(f"the planner name {REFERENCE!r} is kept for the privileged reference (which uses no forecasts)")
    return out


def evaluate_closed_loop(
    scenarios: Sequence[str],
    predictors: Sequence[str | Predictor],
    *,
    planners: Sequence[str | Planner] = ("forecast",),
    latencies: Sequence[str | float] = DEFAULT_LATENCIES,
    episodes: int = 5,
    seed: int = 0,
    steps: int = 200,
    workers: int = 1,
    out: str | Path = "runs/closed_loop",
    env_kwargs: Mapping | None = None,
    sequential: bool = False,
    traces: bool = False,
    perception=None,
    map_source: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    backend: str | Backend = "local",
    ray_address: str | None = None,
    agents: Sequence[str] = ("reactive",),
) -> ClosedLoopResult:
    """Run (or resume) a closed-loop evaluation; write results.jsonl, summary.json, summary.csv.

    Every planner that uses forecasts runs with every predictor (``"none"``: no forecasts at
    all) and every latency mode; the privileged reference runs once per scenario and seed.
    ``perception`` (a checkpoint path, e.g. ``checkpoints/maptrv2.pt``, or a Perception) puts
    a perception module in front of the predictors; ``map_source`` ("perception", the
    default with one, or "gt") says which map they see. Records then name the predictor
    ``<name>@<perception>``; each carries the fingerprint of what produced it, and a resume
    refuses another producer's records under the same names (``overwrite`` replaces them).
    ``backend`` ("local" or "ray", :mod:`bevenv.eval.backend`) runs the episodes; records
    are written here only. ``agents`` lists the modes of the other vehicles to run every
    combination under (:mod:`bevenv.replay`): ``reactive`` (IDM/MOBIL, nuPlan's CLS-R) and
    ``non_reactive`` (the reference's rollout of the seed replayed, CLS-NR); each mode has
    its own reference episodes.
    """
    map_source = resolve_map_source(perception, map_source)
    scenarios = check_run(scenarios, episodes=episodes, steps=steps, workers=workers, seed=seed)
    executor = as_backend(backend, workers, ray_address)  # a bad choice is refused before any work
    is_none = lambda p: isinstance(p, str) and p == NO_PREDICTOR
    named = [p for p in predictors if not is_none(p)]
    resolved = resolve_predictors(named) if named else {}
    order = [NO_PREDICTOR if is_none(p) else (p if isinstance(p, str) else p.name) for p in predictors]
    if not order:
        raise ValueError("no predictors given (use 'none' for a planner without forecasts)")
    plans = _resolve_planners([REFERENCE, *[p for p in planners if p != REFERENCE]])
    modes = list(dict.fromkeys(parse_latency(m) for m in latencies)) or ["none"]
    env_kwargs = json.loads(json.dumps(dict(env_kwargs or {})))
    env_kwargs.pop("ego", None)  # the planner decides who drives
    agent_modes = check_agent_modes(agents, env_kwargs)
    module = check_stack(resolved, perception, map_source)  # every file read and checked before any work
    predictor_fps = {name: component_fingerprint(name, p) for name, p in resolved.items()}
    producers = {f"{pl}/{closed_loop_label(pred, perception, map_source)}":
                 producer(predictor_fps.get(pred), module if pred in resolved else None,
                          planner=component_fingerprint(pl, plans[pl]))
                 for pl in plans for pred in [*order, REFERENCE_PREDICTOR]}
    out_dir = Path(out)
    path = out_dir / RESULTS_FILE
    with OutputLock(out_dir):
        records = load_closed_loop_records(path, steps, env_kwargs, sequential, producers, overwrite)
        done = {episode_key(r): r for r in records}
        traces_dir = str(out_dir / "traces") if traces else None

        def task(scenario, i, planner, predictor, latency, agents, ref=None):
            return ClosedLoopTask(scenario, i, seed + i, planner, predictor, latency, steps, env_kwargs, ref, sequential,
                                  traces_dir, perception, map_source, agents)

        label = lambda pred: closed_loop_label(pred, perception, map_source)

        # Phase 1: the reference rollouts, whose progress the others are normalised by.
        ref_key = lambda s, i, a: (s, seed + i, REFERENCE, REFERENCE_PREDICTOR, "none", a)
        ref_tasks = [task(s, i, REFERENCE, REFERENCE_PREDICTOR, "none", a) for s in scenarios for i in range(episodes)
                     for a in agent_modes if ref_key(s, i, a) not in done]
        combos = [(name, pred, mode, a) for a in agent_modes for name, planner in plans.items() if name != REFERENCE
                  for pred in (order if planner.uses_forecasts else [NO_PREDICTOR])
                  for mode in (modes if planner.uses_forecasts and pred != NO_PREDICTOR else ["none"])]
        key = lambda s, i, c: (s, seed + i, c[0], label(c[1]), c[2], c[3])
        total = len(ref_tasks) + sum(1 for s in scenarios for i in range(episodes) for c in combos if key(s, i, c) not in done)
        job = Job(_episode_in_worker, {"predictors": resolved, "planners": plans}, checkpoint_files(perception),
                  EPISODE_RESOURCES, describe_closed_loop_episode)
        bar = Progress(total, "closed-loop", enabled=progress)
        with executor:
            for _, new in bar.results(executor.run(job, ref_tasks)):
                new = {**new, "producer": producers[producer_label(new)]}
                append_records(path, [new])
                records.append(new)
                done[episode_key(new)] = new
            # Phase 2: every planner x predictor x latency, paired by seed (where the reference ran).
            tasks = []
            for s in scenarios:
                for i in range(episodes):
                    for c in combos:
                        ref = done.get(ref_key(s, i, c[3]))
                        if key(s, i, c) in done:
                            continue
                        if ref is None:
                            bar.skip(describe_closed_loop_episode(task(s, i, *c)), "not run: this seed's reference episode failed")
                        else:
                            tasks.append(task(s, i, *c, ref=ref["metrics"]["progress_m"]))
            for _, new in bar.results(executor.run(job, tasks)):
                new = {**new, "producer": producers[producer_label(new)]}
                append_records(path, [new])
                records.append(new)
        bar.close()
        seeds = range(seed, seed + episodes)
        wanted = {*((REFERENCE, REFERENCE_PREDICTOR, "none", a) for a in agent_modes),
                  *((c[0], label(c[1]), c[2], c[3]) for c in combos)}
        ours = [r for r in records if r["scenario"] in scenarios and r["seed"] in seeds
                and (r["planner"], r["predictor"], r["latency"], record_agents(r)) in wanted]
        summary = summarize_closed_loop(ours)
        write_closed_loop_summary(summary, out_dir)
    bar.raise_failures()
    return ClosedLoopResult(ours, summary, out_dir)


# ---------------------------------------------------------------------- command line
def add_closed_loop_arguments(parser: argparse.ArgumentParser) -> None:
    """The closed-loop options of ``bevenv eval`` (used with ``--closed-loop``)."""
    group = parser.add_argument_group("closed loop (with --closed-loop)")
    group.add_argument("--closed-loop", action="store_true",
                       help="drive the ego with a planner on the forecasts and score nuPlan-style driving metrics")
    group.add_argument("--planners", type=comma_list, default=["forecast"],
                       help="comma-separated planner names (the privileged 'reference' always runs too)")
    group.add_argument("--latency", type=comma_list, default=None,
                       help="comma-separated latency modes: none, measured, or milliseconds (e.g. none,300)")
    group.add_argument("--latency-ms", type=float, default=None,
                       help="shorthand for --latency none,<ms>: every stack with and without this fixed latency")
    group.add_argument("--agents", type=comma_list, default=["reactive"],
                       help="comma-separated modes of the other vehicles: reactive (IDM/MOBIL, nuPlan's CLS-R), "
                            "non_reactive (the reference's rollout of the seed replayed, CLS-NR)")
    group.add_argument("--sequential", action="store_true",
                       help="a slow stack runs one forecast at a time (else it is pipelined: one per step)")
    group.add_argument("--traces", action="store_true", help="also save each episode's arrays under <out>/traces/")
    group.add_argument("--perception", default=None,
                       help="a map-model checkpoint (e.g. checkpoints/maptr.pt) run in front of the predictors (open and closed loop)")
    group.add_argument("--map-source", choices=["gt", "perception"], default=None,
                       help="the map predictors see (default: the perception module's when one is given)")


def closed_loop_latencies(args) -> list[str]:
    modes = list(args.latency or [])
    if args.latency_ms is not None:
        modes = (modes or ["none"]) + [str(args.latency_ms)]
    return modes or list(DEFAULT_LATENCIES)


def run_closed_loop_command(args) -> int:
    """Handler for ``bevenv eval --closed-loop``: runs, prints the table, says where files went.

    Reads ``scenarios``, ``predictors``, ``episodes``, ``seed``, ``steps``, ``workers``,
    ``out``, ``quiet`` (the shared eval options) and the options of
    :func:`add_closed_loop_arguments`. ``--out`` left at the open-loop default
    (``runs/eval``) becomes ``runs/closed_loop``.
    """
    out = args.out if args.out not in (None, "runs/eval") else "runs/closed_loop"
    result = evaluate_closed_loop(
        args.scenarios, args.predictors, planners=args.planners, latencies=closed_loop_latencies(args),
        episodes=args.episodes, seed=args.seed, steps=args.steps, workers=args.workers, out=out,
        sequential=args.sequential, traces=args.traces, progress=not args.quiet, overwrite=getattr(args, "overwrite", False),
        backend=getattr(args, "backend", "local"), ray_address=getattr(args, "ray_address", None),
        perception=getattr(args, "perception", None), map_source=getattr(args, "map_source", None),
        agents=getattr(args, "agents", ["reactive"]),
    )
    print(format_closed_loop_table(result.summary))
    print(f"results in {result.out_dir}/: results.jsonl, summary.json, summary.csv")
    return 0
