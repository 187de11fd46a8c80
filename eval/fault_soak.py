"""Fault soak: Ray evaluations with a random busy worker SIGKILLed mid-run, checked record by record.

Each run evaluates the same episodes on a local Ray of 2 CPUs while a killer thread, after
a random delay (5-50 % of half the local 1-worker run's time, so inside the run), SIGKILLs one of this Ray session's workers that is running an episode (its
process title is ``ray::<task function>``), a random one when both are. The run's ``results.jsonl`` must then hold
every (scenario, seed, predictor, protocol) exactly once, equal to a reference run on the
local backend (timings aside). Run it with::

    python -m bevenv.eval.fault_soak --runs 20
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from .backend import RayBackend, start_local_ray
from .runner import RESULTS_FILE, _episode_in_worker, evaluate

TASK_TITLE = f"ray::{_episode_in_worker.__name__}"


@dataclass(frozen=True)
class SoakRun:
    killed: int | None  # pid of the worker killed; None when the run ended before the kill was due
    records: int
    duplicated: int
    lost: int
    differing: int  # records not equal to the reference's (or not in it)


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
    except OSError:
        return ""


def _parent(pid: int) -> int:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return -1


def busy_workers(raylet: int) -> list[int]:
    """This Ray session's worker processes that are running an episode right now."""
    pids = [int(p) for p in os.listdir("/proc") if p.isdigit()]
    return [p for p in pids if _cmdline(p).startswith(TASK_TITLE) and _parent(p) == raylet]


def _raylet_pid() -> int:
    """The raylet of the Ray this driver started: the parent of its workers."""
    import ray

    return ray.get(ray.remote(lambda: os.getppid()).options(num_cpus=0).remote())


def _kill_one_later(raylet: int, delay: float, killed: list, run_over: threading.Event) -> None:
    """After ``delay`` s, SIGKILL the first worker seen running an episode (a random one of
    those running), unless the run ends first."""
    if run_over.wait(delay):
        return
    while not run_over.is_set():
        workers = busy_workers(raylet)
        if workers:
            pid = random.choice(workers)
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            return
        time.sleep(0.02)


def _key(r: dict) -> tuple:
    return r["scenario"], r["seed"], r["predictor"], r["protocol"]


def _strip(r: dict) -> str:
    return json.dumps({k: v for k, v in r.items() if k != "timings_ms"}, sort_keys=True)


def soak(runs: int, episodes: int = 6, steps: int = 60, seed: int = 0) -> list[SoakRun]:
    """Evaluations on Ray until ``runs`` of them had a worker killed mid-episode."""
    import ray

    settings = dict(episodes=episodes, steps=steps, seed=seed, progress=False)
    scenarios, predictors = ["Roundabout"], ["constant_velocity"]
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        reference = {_key(r): _strip(r) for r in evaluate(scenarios, predictors, out=Path(tmp) / "local", **settings).records}
        half_run_s = (time.perf_counter() - start) / 2  # about a 2-worker run's length
        start_local_ray(2)
        raylet = _raylet_pid()
        out = []
        for k in range(2 * runs):  # until ``runs`` runs had a worker killed (a run can end before its kill is due)
            if sum(r.killed is not None for r in out) == runs:
                break
            killed: list[int] = []
            run_over = threading.Event()
            delay = random.uniform(0.05, 0.5) * half_run_s  # inside the run, whatever the machine's load
            killer = threading.Thread(target=_kill_one_later, args=(raylet, delay, killed, run_over))
            killer.start()
            folder = Path(tmp) / f"ray{k}"
            evaluate(scenarios, predictors, out=folder, backend=RayBackend(), workers=2, **settings)
            run_over.set()
            killer.join()
            records = [json.loads(line) for line in (folder / RESULTS_FILE).read_text().splitlines()]
            counts = Counter(_key(r) for r in records)
            out.append(SoakRun(killed[0] if killed else None, len(records), sum(c - 1 for c in counts.values() if c > 1),
                               len(set(reference) - set(counts)),
                               sum(1 for r in records if _strip(r) != reference.get(_key(r)))))
            print(f"run {k + 1}: {out[-1]}", flush=True)
        ray.shutdown()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20, help="runs with a worker killed (runs whose kill came too late are extra)")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--steps", type=int, default=60)
    args = parser.parse_args()
    results = soak(args.runs, args.episodes, args.steps)
    hit = [r for r in results if r.killed is not None]
    print(f"{len(results)} runs, {len(hit)} with a worker killed mid-episode; "
          f"lost {sum(r.lost for r in results)}, duplicated {sum(r.duplicated for r in results)}, "
          f"differing {sum(r.differing for r in results)} records")


if __name__ == "__main__":
    main()
