"""Scaling benchmark: open-loop episodes per minute on the local and the Ray backend.

The same evaluation (same scenarios, seeds, steps, predictors) runs into a fresh folder with
each backend at each worker count, the configurations interleaved and repeated so that
load from elsewhere on a shared machine falls on all of them alike; medians are reported.
A run's time is the whole ``evaluate`` call, as a user waits for it: the local pool's
spawn-and-import and a Ray worker's first import are inside it, the start of the local Ray
itself is not (it is reported on its own). Ray's per-task overhead is the wall time of
tasks that do nothing, on warm workers (the local pool has no steady per-task cost worth
the name: it pays its start-up once per run, inside the rates).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from .backend import Job, LocalBackend, RayBackend
from .runner import evaluate

NO_OP_TASKS = 200


@dataclass
class BackendBench:
    """Episodes per minute by (backend, workers), one value per repeat."""

    episodes: int
    rates: dict[tuple[str, int], list[float]] = field(default_factory=dict)
    ray_start_s: list[float] = field(default_factory=list)
    ray_overhead_ms: dict[int, float] = field(default_factory=dict)  # by workers

    def median(self, backend: str, workers: int) -> float:
        return statistics.median(self.rates[backend, workers])


def _no_op(task, shared):
    return task


def _overhead_ms(backend: RayBackend, workers: int) -> float:
    """Wall ms per do-nothing task, x workers: what a task costs beyond its own work."""
    job = Job(_no_op)
    list(backend.run(job, range(2 * workers)))  # warm: workers started and holding the job
    start = time.perf_counter()
    list(backend.run(job, range(NO_OP_TASKS)))
    return (time.perf_counter() - start) * 1e3 * workers / NO_OP_TASKS


def run_backend_bench(scenarios: Sequence[str], predictors: Sequence[str], *, episodes: int, steps: int,
                      workers: Sequence[int] = (1, 2), repeats: int = 3, seed: int = 0, env_kwargs=None) -> BackendBench:
    import ray

    bench = BackendBench(episodes * len(scenarios))
    run = lambda out, backend, w: evaluate(scenarios, predictors, episodes=episodes, steps=steps, seed=seed, workers=w,
                                           out=out, progress=False, backend=backend, env_kwargs=env_kwargs)
    for repeat in range(repeats):
        for w in workers:
            order = ("local", "ray") if repeat % 2 == 0 else ("ray", "local")
            for name in order:
                with tempfile.TemporaryDirectory() as tmp:
                    if name == "local":
                        start = time.perf_counter()
                        run(Path(tmp), LocalBackend(w), w)
                        elapsed = time.perf_counter() - start
                    else:
                        start = time.perf_counter()
                        ray.init(address="local", num_cpus=w, include_dashboard=False, log_to_driver=False)
                        bench.ray_start_s.append(time.perf_counter() - start)
                        backend = RayBackend(workers=w)
                        start = time.perf_counter()
                        run(Path(tmp), backend, w)
                        elapsed = time.perf_counter() - start
                        if repeat == 0:
                            bench.ray_overhead_ms[w] = _overhead_ms(backend, w)
                        ray.shutdown()
                bench.rates.setdefault((name, w), []).append(bench.episodes / elapsed * 60.0)
    return bench


def format_backend_bench(bench: BackendBench, workers: Sequence[int] = (1, 2)) -> str:
    lines = [f"{bench.episodes} episodes per run", "",
             "| backend | workers | episodes/min (median) | every run |", "|---|---|---|---|"]
    for w in workers:
        for name in ("local", "ray"):
            runs = ", ".join(f"{r:.1f}" for r in bench.rates[name, w])
            lines.append(f"| {name} | {w} | {bench.median(name, w):.1f} | {runs} |")
    lines.append("")
    for w in workers:
        lines.append(f"- ray / local at {w} worker(s): {bench.median('ray', w) / bench.median('local', w):.3f}"
                     " (target >= 0.90)")
    if len(workers) > 1:
        lo, hi = min(workers), max(workers)
        for name in ("local", "ray"):
            lines.append(f"- {name}: {hi} workers / {lo}: {bench.median(name, hi) / bench.median(name, lo):.2f}x"
                         + (" (target >= 1.7x)" if name == "ray" else ""))
    for w, ms in bench.ray_overhead_ms.items():
        lines.append(f"- Ray per-task overhead, {w} worker(s): {ms:.2f} ms per task ({NO_OP_TASKS} no-op tasks, warm workers)")
    lines.append(f"- local Ray start-up (ray.init, not in the rates): median {statistics.median(bench.ray_start_s):.2f} s")
    return "\n".join(lines)
