"""The open-loop evaluation runner behind ``bevenv eval``.

Episode i of a scenario is reset with seed ``seed + i``; the ego is driven by highway-env's
IDM/MOBIL autopilot (``env_kwargs={"ego": "agent"}``: the IDLE meta-action instead), never
by the forecasts, so the rollout does not depend on the predictors: every predictor of a
run forecasts on the same observations (a paired comparison), and a predictor added later
sees the same rollouts again. Each finished episode appends its records to
``results.jsonl`` (flushed and fsynced), one per predictor x protocol, each with the
fingerprint of what produced it (``producer``, see :mod:`bevenv.eval.provenance`); a run
started again on the same folder reads them, drops a half-written tail, refuses records of
another producer under the same name (``overwrite=True`` replaces them), and runs only
what is missing. One run at a time may write a folder (:class:`~bevenv.eval.output.OutputLock`).
"""

from __future__ import annotations

import json
import os
import sys
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..atomic import write_text_atomic
from ..env import BevEnv, idle_action
from ..predictor import Predictor, make_predictor
from ..scenarios import get_scenario
from ..world import WorldState
from ..wrappers import MAP_INPUTS, ForecastingModule, check_map_classes
from .backend import Backend, Job, Progress, Resources, as_backend, local_file
from .forecasting import PROTOCOLS, OpenLoopScorer, sample_means
from .output import OutputLock
from .provenance import component_fingerprint, file_sha256, producer, refuse_or_drop_stale
from .summary import SummaryRow, summarize, write_summary

RESULTS_FILE = "results.jsonl"
DEFAULT_EGO = "autopilot"  # the API's and the CLI's: who drives the ego in open-loop runs
OPEN_LOOP_KEYS = ("scenario", "episode", "seed", "predictor", "protocol", "max_steps", "env_kwargs", "metrics")


@dataclass(frozen=True)
class EpisodeTask:
    """One episode to run: which predictors still need it, and the run's settings."""

    scenario: str
    episode: int
    seed: int
    predictors: tuple[str, ...]
    max_steps: int
    env_kwargs: dict = field(default_factory=dict)
    perception: str | None = None  # a perception checkpoint, loaded once per process
    map_source: str = "gt"


@dataclass(frozen=True)
class EvalResult:
    records: list[dict]  # every record of the run's scenarios x predictors x seeds
    summary: list[SummaryRow]
    out_dir: Path


# ---------------------------------------------------------------------- one episode
def run_episode(task: EpisodeTask, predictors: Mapping[str, Predictor], perception=None) -> list[dict]:
    """Roll one episode out, forecast with every predictor each step, score, make records.
    ``perception``: a Perception object to use instead of loading ``task.perception``."""
    env = BevEnv(task.scenario, **task.env_kwargs)
    perception = load_perception(task.perception) if perception is None else perception
    module = ForecastingModule.for_env(env, predictors, perception, task.map_source)
    scorer = OpenLoopScorer()
    action = idle_action(env.action_space)
    timings: dict[str, dict[str, list[float]]] = {name: {} for name in predictors}

    def observe(obs: dict, info: dict) -> None:
        state = WorldState.from_dict(info["world_state"])
        out = module(obs, state)
        scorer.add(state, out.forecasts)
        for name in predictors:
            for stage, ms in {**env.last_timings, **out.timings, "predict": out.predict_ms[name]}.items():
                timings[name].setdefault(stage, []).append(ms)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs, info = env.reset(seed=task.seed)
        module.reset()
        observe(obs, info)
        steps = 0
        while steps < task.max_steps:
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            observe(obs, info)
            if terminated or truncated:
                break
    env.close()
    samples = scorer.samples()
    return [
        {
            "scenario": task.scenario, "episode": task.episode, "seed": task.seed,
            "predictor": name, "protocol": protocol,
            "steps": steps, "max_steps": task.max_steps, "env_kwargs": task.env_kwargs,
            "n_samples": len(next(iter(samples[name, protocol].values()), [])),
            "metrics": sample_means(samples[name, protocol]),
            "timings_ms": {stage: float(np.median(v)) for stage, v in timings[name].items()},
        }
        for name in predictors for protocol in PROTOCOLS
    ]


def stack_label(predictor: str, perception=None, map_source: str = "gt") -> str:
    """How records name a predictor behind a perception module: ``name@perception``
    (``name@perception:gt-map`` when it is handed the GT map instead)."""
    if perception is None:
        return predictor
    name = Path(perception).stem if isinstance(perception, (str, Path)) else getattr(perception, "name", type(perception).__name__)
    return f"{predictor}@{name}" if map_source == "perception" else f"{predictor}@{name}:gt-map"


def check_run(scenarios: Sequence[str], seed: int | None = None, **counts: int) -> list[str]:
    """The scenarios by their registered names; ``seed`` a non-negative integer (numpy's
    seeding refuses negative ones) and every count a positive integer, or ValueError."""
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool) or seed < 0):
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    for name, value in counts.items():
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    names = [get_scenario(s).name for s in scenarios]
    if not names:
        raise ValueError("no scenarios given")
    return names


def resolve_map_source(perception, map_source: str | None) -> str:
    """The map predictors see: the perception module's by default when there is one."""
    if map_source is None:
        return "perception" if perception is not None else "gt"
    if map_source == "perception" and perception is None:
        raise ValueError("map_source='perception' needs a perception module (a checkpoint path)")
    return map_source


_PERCEPTION_CACHE: dict[str, object] = {}


def load_perception(perception):
    """A Perception from a checkpoint path (cached per process, one torch thread) or as given."""
    if perception is None or not isinstance(perception, (str, Path)):
        return perception
    path = local_file(perception)  # on a Ray worker: its shipped copy
    key = f"{path}@{file_sha256(path)}"  # a file replaced under the same name is loaded again
    if key not in _PERCEPTION_CACHE:
        from ..agents.perception.runtime import MapPerception

        _PERCEPTION_CACHE[key] = MapPerception(path, threads=1)
    return _PERCEPTION_CACHE[key]


# ---------------------------------------------------------------------- results file
def read_records(path: Path, required: Sequence[str] = ()) -> tuple[list[dict], bool]:
    """The complete records of a results file, and whether a half-written tail was dropped.

    Every record must be a JSON object holding the ``required`` keys."""
    if not path.exists():
        return [], False
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    records = []
    for number, line in enumerate(data[:end].splitlines(), 1):
        if line.strip():
            try:
                record = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError) as err:
                raise ValueError(f"{path}:{number} is not a JSON record ({err}); only the last line may be half-written") from None
            missing = [k for k in required if not isinstance(record, dict) or k not in record]
            if missing:
                raise ValueError(f"{path}:{number} is not a bevenv results record (missing {missing}); "
                                 "give this run another --out or remove the line")
            records.append(record)
    return records, end < len(data)


def append_records(path: Path, records: list[dict]) -> None:
    """Append in one write, then flush and fsync, so a crash loses at most this episode."""
    with path.open("a") as f:
        f.write("".join(json.dumps(r) + "\n" for r in records))
        f.flush()
        os.fsync(f.fileno())


def _rewrite(path: Path, records: list[dict]) -> None:
    write_text_atomic(path, "".join(json.dumps(r) + "\n" for r in records))


def _episode_key(record: dict) -> tuple[str, int, str]:
    return record["scenario"], record["seed"], record["predictor"]


def complete_records(records: list[dict]) -> list[dict]:
    """Records of (scenario, seed, predictor) episodes that hold every protocol, first copy kept."""
    first: dict[tuple, dict] = {}
    for r in records:
        first.setdefault((*_episode_key(r), r["protocol"]), r)
    protocols: dict[tuple, set[str]] = {}
    for r in first.values():
        protocols.setdefault(_episode_key(r), set()).add(r["protocol"])
    return [r for r in first.values() if protocols[_episode_key(r)] == set(PROTOCOLS)]


def _check_settings(records: list[dict], max_steps: int, env_kwargs: dict, path: Path) -> None:
    for r in records:
        if r["max_steps"] != max_steps or r["env_kwargs"] != env_kwargs:
            raise ValueError(
                f"{path} holds episodes run with steps={r['max_steps']}, env_kwargs={r['env_kwargs']}; "
                f"this run asks for steps={max_steps}, env_kwargs={env_kwargs}: use another output folder"
            )


def load_for_resume(path: Path, max_steps: int, env_kwargs: dict, producers: dict[str, dict] | None = None,
                    overwrite: bool = False) -> list[dict]:
    """Complete records already on disk from this run's producers (``producers``: label ->
    fingerprint; another producer's records are refused, or dropped with ``overwrite``);
    the file is rewritten (atomically) without the rest."""
    records, torn = read_records(path, ("kind",) if _holds_closed_loop(path) else OPEN_LOOP_KEYS)
    if any(r.get("kind") == "closed_loop" for r in records):
        raise ValueError(f"{path} holds closed-loop records; give the open-loop run its own --out")
    kept = refuse_or_drop_stale(complete_records(records), producers or {}, path, overwrite)
    _check_settings(kept, max_steps, env_kwargs, path)
    if torn or len(kept) != len(records):
        _rewrite(path, kept)
    return kept


def _holds_closed_loop(path: Path) -> bool:
    """Whether the file's first record is a closed-loop one (read with the keys of its kind)."""
    if not path.exists():
        return False
    with path.open("rb") as f:
        first = f.readline()
    try:
        return json.loads(first).get("kind") == "closed_loop"
    except (ValueError, AttributeError):
        return False


# ---------------------------------------------------------------------- the run
def resolve_named(items: Sequence, make, kind: str) -> dict:
    """Names are made from a registry (``make``); instances are used as given, keyed by
    their name. A name listed twice is refused."""
    out = {}
    for item in items:
        obj = make(item) if isinstance(item, str) else item
        name = item if isinstance(item, str) else obj.name
        if name in out:
            raise ValueError(f"{kind} {name!r} is listed twice")
        out[name] = obj
    return out


def resolve_predictors(predictors: Sequence[str | Predictor]) -> dict[str, Predictor]:
    out = resolve_named(predictors, make_predictor, "predictor")
    if not out:
        raise ValueError("no predictors given")
    return out


def plan_tasks(scenarios: Sequence[str], predictors: Sequence[str], episodes: int, seed: int, max_steps: int,
               env_kwargs: dict, done: set[tuple[str, int, str]]) -> list[EpisodeTask]:
    """Every episode some predictor still needs, with just those predictors."""
    tasks = []
    for scenario in scenarios:
        for i in range(episodes):
            missing = tuple(p for p in predictors if (scenario, seed + i, p) not in done)
            if missing:
                tasks.append(EpisodeTask(scenario, i, seed + i, missing, max_steps, env_kwargs))
    return tasks


EPISODE_RESOURCES = Resources(cpus=1, memory_mb=1024)  # measured: 0.47 GB peak RSS, 0.57 GB with a map model


def describe_episode(task) -> str:
    """How a failed episode is reported: scenario, episode, seed."""
    return f"{task.scenario} episode {task.episode} (seed {task.seed})"


def checkpoint_files(perception) -> tuple[str, ...]:
    """The checkpoint a run ships to its workers (none for an in-memory Perception)."""
    return (str(perception),) if isinstance(perception, (str, Path)) else ()


def _episode_in_worker(task: EpisodeTask, shared: Mapping) -> list[dict]:
    return run_episode(task, {name: shared["predictors"][name] for name in task.predictors})


def evaluate(
    scenarios: Sequence[str],
    predictors: Sequence[str | Predictor],
    *,
    episodes: int = 5,
    seed: int = 0,
    steps: int = 200,
    workers: int = 1,
    out: str | Path = "runs/eval",
    env_kwargs: Mapping | None = None,
    perception: str | None = None,
    map_source: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    backend: str | Backend = "local",
    ray_address: str | None = None,
    batch_envs: int = 1,
) -> EvalResult:
    """Run (or resume) an open-loop evaluation; write results.jsonl, summary.json and summary.csv.

    ``predictors`` are registry names or Predictor instances (with ``workers > 1`` each
    worker gets a pickled copy). ``env_kwargs`` go to every BevEnv (e.g. ``image_size``;
    ``ego`` defaults to ``"autopilot"``, as on the command line). ``perception`` (a
    map-model checkpoint) runs in front of the predictors, every step; ``map_source``
    ("perception", the default with one, or "gt") is the map they see, and records name
    them ``<name>@<perception>``. ``results.jsonl`` keeps every episode ever run into
    ``out``; the summary files cover this call's scenarios, predictors and seeds only.
    ``overwrite`` replaces records of another producer under the same name. ``backend``
    ("local" or "ray", :mod:`bevenv.eval.backend`) runs the episodes; records are written
    here only. ``batch_envs`` > 1 (with ``perception``, on the local backend) runs that many
    episodes side by side in one process, the map model batched across them (instead of
    ``workers``).
    """
    map_source = resolve_map_source(perception, map_source)
    scenarios = check_run(scenarios, episodes=episodes, steps=steps, workers=workers, seed=seed, batch_envs=batch_envs)
    if batch_envs > 1 and (perception is None or workers > 1 or backend != "local"):
        raise ValueError(f"batch_envs={batch_envs} batches the perception model across episodes of one local process: "
                         f"it needs a perception checkpoint, workers=1 and the local backend "
                         f"(got perception={perception!r}, workers={workers}, backend={backend!r})")
    executor = as_backend(backend, workers, ray_address)  # a bad choice is refused before any work
    specs = resolve_predictors(predictors)
    module = check_stack(specs, perception, map_source)  # every file read and checked before any work
    resolved = {stack_label(name, perception, map_source): p for name, p in specs.items()}
    producers = {stack_label(name, perception, map_source): producer(component_fingerprint(name, p), module)
                 for name, p in specs.items()}
    env_kwargs = json.loads(json.dumps({"ego": DEFAULT_EGO, **dict(env_kwargs or {})}))  # as it reads back
    out_dir = Path(out)
    path = out_dir / RESULTS_FILE
    with OutputLock(out_dir):
        records = load_for_resume(path, steps, env_kwargs, producers, overwrite)
        done = {_episode_key(r) for r in records}
        tasks = [replace(task, perception=None if perception is None else str(perception), map_source=map_source)
                 for task in plan_tasks(scenarios, list(resolved), episodes, seed, steps, env_kwargs, done)]
        report_reuse(path, len(scenarios) * episodes * len(resolved) - sum(len(t.predictors) for t in tasks))
        job = Job(_episode_in_worker, {"predictors": resolved}, checkpoint_files(perception), EPISODE_RESOURCES,
                  describe_episode)
        bar = Progress(len(tasks), "eval", enabled=progress)
        with executor:
            outcomes = batched_outcomes(tasks, resolved, batch_envs) if batch_envs > 1 else executor.run(job, tasks)
            for _, new in bar.results(outcomes):
                new = [{**r, "producer": producers[r["predictor"]]} for r in new]
                append_records(path, new)
                records += new
        bar.close()
        seeds = range(seed, seed + episodes)
        ours = [r for r in records if r["scenario"] in scenarios and r["predictor"] in resolved and r["seed"] in seeds]
        summary = summarize(ours)
        write_summary(summary, out_dir)
    bar.raise_failures()
    return EvalResult(ours, summary, out_dir)


def batched_outcomes(tasks: list[EpisodeTask], predictors: dict[str, Predictor], batch_envs: int):
    """(task, records) pairs of episodes run ``batch_envs`` at a time (:mod:`bevenv.eval.batched`)."""
    from .batched import run_tasks_batched

    return ((None, records) for records in run_tasks_batched(tasks, predictors, batch_envs))


def report_reuse(path: Path, episodes: int) -> None:
    """Say on stderr when finished episodes are taken from the folder rather than run."""
    if episodes:
        print(f"{path}: reusing {episodes} finished episode(s) of the same producers", file=sys.stderr)


def check_stack(predictors: Mapping[str, Predictor], perception, map_source: str):
    """The perception module, loaded (so a bad checkpoint fails before any work), and every
    predictor checked against the map it will get."""
    module = load_perception(perception)
    if map_source == "perception":
        for name, predictor in predictors.items():
            if predictor.requires & MAP_INPUTS:
                check_map_classes(name, predictor, module)
    return module
