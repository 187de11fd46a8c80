"""Scaling benchmark: open-loop episodes per minute on the local and the Ray backend.

The same evaluation (same scenarios, seeds, steps, predictors) runs into a fresh folder with
each backend at each worker count, the configurations interleaved and repeated so that load
from elsewhere on a shared machine falls on all of them alike; medians are reported. Every
run is timed once and read two ways, from the moments its episodes reached the driver:

- **end to end**: episodes / the whole ``evaluate`` call, as a user waits for it. The local
  pool's spawn and its workers' imports are inside it, and so are a Ray worker's imports
  and its fetch of the run's shared objects on its first task; the start of the local Ray
  itself (``ray.init``) is not, it is reported on its own (a cluster is already running).
- **steady state**: the rate while every worker is busy past its first episode and before
  the run drains (:func:`steady_rate`), so one-off costs of either backend fall outside it
  alike. What the end-to-end time holds beyond ``episodes / steady rate`` is the run's
  one-off cost (:func:`one_off_s`).

The per-task overhead is measured the same way on do-nothing tasks: worker-milliseconds per
task at the steady rate (the local backend with one worker runs tasks as function calls).
"""

from __future__ import annotations

import os
import platform
import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

from .backend import Backend, Job, LocalBackend, RayBackend, start_local_ray
from .runner import evaluate

NO_OP_TASKS = 400
BACKEND_NAMES = ("local", "ray")


def steady_rate(finished_s: Sequence[float], workers: int) -> float:
    """Tasks per second between the ``workers``-th and the ``(n - workers)``-th finish.

    Before the first window edge some worker may still be starting (spawn, imports, its
    first task's fetch); after the second some worker may sit idle with nothing left to
    take. Between them every worker is busy, so n - 2 * workers tasks finish there."""
    finished = sorted(finished_s)
    n = len(finished)
    if n < 2 * workers + 2:
        raise ValueError(f"a steady rate of {workers} worker(s) needs at least {2 * workers + 2} tasks, got {n}")
    span = finished[n - workers - 1] - finished[workers - 1]
    if span <= 0:
        raise ValueError("the tasks inside the steady window all finished at the same moment: time them longer")
    return (n - 2 * workers) / span


def one_off_s(finished_s: Sequence[float], workers: int) -> float:
    """What a run took beyond its tasks at the steady rate: start-up, first-task warm-up, drain."""
    return max(finished_s) - len(finished_s) / steady_rate(finished_s, workers)


@dataclass(frozen=True)
class RunTiming:
    """One timed run: when each task's result reached the driver, in s from the run's start."""

    backend: str
    workers: int
    finished_s: tuple[float, ...]
    load: float  # 1-minute load average when the run started

    @property
    def end_to_end_per_min(self) -> float:
        return len(self.finished_s) / max(self.finished_s) * 60.0

    @property
    def steady_per_min(self) -> float:
        return steady_rate(self.finished_s, self.workers) * 60.0

    @property
    def one_off_s(self) -> float:
        return one_off_s(self.finished_s, self.workers)


class _Clocked:
    """A backend that notes when each task's result reaches the driver."""

    def __init__(self, inner: Backend):
        self.inner, self.start, self.finished = inner, time.perf_counter(), []

    def __enter__(self) -> _Clocked:
        self.inner.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.inner.__exit__(*exc)

    def run(self, job: Job, tasks: Sequence) -> Iterator[tuple[Any, Any]]:
        for outcome in self.inner.run(job, tasks):
            self.finished.append(time.perf_counter() - self.start)
            yield outcome


@dataclass
class BackendBench:
    """Every timed run, the per-task overheads, and the local Ray's start-up times."""

    episodes: int
    settings: str
    runs: list[RunTiming] = field(default_factory=list)
    per_task_ms: dict[tuple[str, int], list[float]] = field(default_factory=dict)
    ray_start_s: list[float] = field(default_factory=list)

    def median(self, backend: str, workers: int, measure: str) -> float:
        return statistics.median(getattr(r, measure) for r in self.runs if (r.backend, r.workers) == (backend, workers))


def _no_op(task, shared):
    return task


def _per_task_ms(backend: Backend, workers: int) -> float:
    """Worker-milliseconds per do-nothing task at the steady rate."""
    clocked = _Clocked(backend)
    for _ in clocked.run(Job(_no_op), range(NO_OP_TASKS)):
        pass
    return workers / steady_rate(clocked.finished, workers) * 1e3


def _timed_run(bench: BackendBench, name: str, workers: int, run) -> None:
    """One evaluation on a fresh backend (a fresh local Ray for ``ray``), then its per-task overhead."""
    import ray

    load = os.getloadavg()[0]
    if name == "ray":
        start = time.perf_counter()
        start_local_ray(workers)
        bench.ray_start_s.append(time.perf_counter() - start)
    backend = LocalBackend(workers) if name == "local" else RayBackend(workers=workers)
    try:
        clocked = _Clocked(backend)
        run(clocked, workers)
        bench.runs.append(RunTiming(name, workers, tuple(clocked.finished), load))
        bench.per_task_ms.setdefault((name, workers), []).append(_per_task_ms(backend, workers))
    finally:
        if name == "ray":
            ray.shutdown()


def run_backend_bench(scenarios: Sequence[str], predictors: Sequence[str], *, episodes: int, steps: int,
                      workers: Sequence[int] = (1, 2), repeats: int = 3, seed: int = 0, env_kwargs=None) -> BackendBench:
    import ray

    total = episodes * len(scenarios)
    if total < 2 * max(workers) + 2:
        raise ValueError(f"--episodes: {total} episodes per run leave no steady window at {max(workers)} workers; "
                         f"give at least {2 * max(workers) + 2} (a few times that for a stable rate)")
    settings = (f"scenarios {','.join(scenarios)}, predictors {','.join(predictors)}, {total} episodes of {steps} steps "
                f"per run, seed {seed}, workers {','.join(map(str, workers))}, {repeats} repeats; {os.cpu_count()} CPUs "
                f"({platform.processor() or platform.machine()}), OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
                f"Ray {ray.__version__}")
    bench = BackendBench(total, settings)
    with tempfile.TemporaryDirectory() as tmp:
        counter = iter(range(10**9))
        run = lambda backend, w: evaluate(scenarios, predictors, episodes=episodes, steps=steps, seed=seed, workers=w,
                                          out=Path(tmp) / str(next(counter)), progress=False, backend=backend,
                                          env_kwargs=env_kwargs)
        for repeat in range(repeats):
            for w in workers:
                for name in BACKEND_NAMES if repeat % 2 == 0 else BACKEND_NAMES[::-1]:
                    _timed_run(bench, name, w, run)
    return bench


def format_backend_bench(bench: BackendBench, workers: Sequence[int] = (1, 2)) -> str:
    med = bench.median
    loads = [r.load for r in bench.runs]
    lines = [bench.settings,
             f"load average (1 min) at the runs' starts: min {min(loads):.2f}, median {statistics.median(loads):.2f}, "
             f"max {max(loads):.2f}", "",
             "| backend | workers | steady episodes/min | end-to-end episodes/min | one-off s per run | per-task ms |",
             "|---|---|---|---|---|---|"]
    for w in workers:
        for name in BACKEND_NAMES:
            lines.append(f"| {name} | {w} | {med(name, w, 'steady_per_min'):.1f} | {med(name, w, 'end_to_end_per_min'):.1f} | "
                         f"{med(name, w, 'one_off_s'):.2f} | {statistics.median(bench.per_task_ms[name, w]):.3f} |")
    lines += ["", "Medians over the repeats. steady: every worker busy, past its first episode (one-off costs "
              "excluded alike); end to end: the whole evaluate call (the local Ray's own start excluded, below).", ""]
    for w in workers:
        ratio = lambda m: med("ray", w, m) / med("local", w, m)
        lines.append(f"- ray / local at {w} worker(s): steady {ratio('steady_per_min'):.3f}, "
                     f"end to end {ratio('end_to_end_per_min'):.3f} (target >= 0.90)")
    if len(workers) > 1:
        lo, hi = min(workers), max(workers)
        for name in BACKEND_NAMES:
            ratio = lambda m: med(name, hi, m) / med(name, lo, m)
            lines.append(f"- {name}, {hi} workers / {lo}: steady {ratio('steady_per_min'):.2f}x, "
                         f"end to end {ratio('end_to_end_per_min'):.2f}x" + (" (target >= 1.7x)" if name == "ray" else ""))
    start = statistics.median(bench.ray_start_s)
    lines.append(f"- local Ray start-up (ray.init, outside the rates): median {start:.2f} s")
    for w in workers:
        with_start = bench.episodes / (bench.episodes / med("ray", w, "end_to_end_per_min") * 60.0 + start) * 60.0
        lines.append(f"- ray at {w} worker(s) end to end with that start counted (a laptop, no cluster running): "
                     f"{with_start:.1f} episodes/min, {with_start / med('local', w, 'end_to_end_per_min'):.3f} of local")
    return "\n".join(lines)
