"""``bevenv bench-loop``: the default stack's closed-loop step and evaluation throughput.

Step: the default stack (the map model behind the predictor, driving the ``forecast``
planner) in closed loop on held-out seeds, once with the reference encoder
(``MapPerception(fast=False)``) and once with the fast one, episode by episode alternating on
the same seeds. Per stage (sim, history, map, render, encode, decode, predict, route, plan)
the median over every step of every episode; the step is their sum.

Throughput: the same open-loop evaluation (``bevenv eval`` with ``--perception``) run one
episode at a time and with ``batch_envs`` episodes side by side, timed in wall-clock and in
this process's CPU time (threads of a batch can use more than one core: episodes per CPU
minute is the fair comparison on a shared machine). Both write to fresh temporary folders.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import torch

LOOP_STAGES = ("sim", "history", "map", "render", "encode", "decode", "predict", "route", "plan")
PATHS = ("reference", "fast")


def run_step_bench(perception: str, predictor: str = "hivt", planner: str = "forecast", scenario: str = "Intersection",
                   episodes: int = 4, steps: int = 60, seed: int = 2_000_000, threads: int = 1) -> dict:
    from ..agents.perception.runtime import MapPerception
    from ..agents.planners import LatencyBuffer, make_planner
    from ..env import BevEnv
    from ..predictor import make_predictor
    from ..observation import camera_frame
    from ..wrappers import ForecastingModule
    from .closed_loop import closed_loop_rollout

    torch.set_num_threads(max(1, threads))
    driver = MapPerception(perception)  # the fast stack drives
    encoders = {p: MapPerception(perception, fast=p == "fast") for p in PATHS}  # re-encode each observation, paired
    episode_ms: dict[str, list[float]] = {}  # per-episode medians of the driving stack's stages
    encode_ms: dict[str, list[float]] = {p: [] for p in PATHS}

    def time_encoders(view) -> None:
        cams, pose = camera_frame(view.obs, env.rig.names), view.obs["ego_pose"]
        for p in (PATHS if view.step % 2 == 0 else PATHS[::-1]):
            start = time.perf_counter()
            encoders[p].encode(cams, pose)
            encode_ms[p].append((time.perf_counter() - start) * 1e3)

    for i in range(episodes):
        env = BevEnv(scenario, ego="agent")
        module = ForecastingModule.for_env(env, {predictor: make_predictor(predictor)}, driver, "perception")
        for enc in encoders.values():
            enc.reset()
        _, book = closed_loop_rollout(env, make_planner(planner), module, predictor, LatencyBuffer("none"), seed + i, steps,
                                      on_step=time_encoders)
        env.close()
        for stage, ms in book["timings_ms"].items():
            episode_ms.setdefault(stage, []).append(ms)
    shared = {s: statistics.median(episode_ms[s]) if episode_ms.get(s) else 0.0 for s in LOOP_STAGES}
    med = {p: {**shared, "encode": statistics.median(encode_ms[p])} for p in PATHS}
    for p in PATHS:
        med[p]["step"] = sum(med[p][s] for s in LOOP_STAGES)
    return {"perception": perception, "predictor": predictor, "planner": planner, "scenario": scenario,
            "episodes": episodes, "steps": steps, "seed": seed, "threads": torch.get_num_threads(), "median_ms": med,
            "speedup": med["reference"]["step"] / med["fast"]["step"]}


def format_step_bench(r: dict) -> str:
    head = f"{'encoder':10s} | " + " ".join(f"{s:>7s}" for s in LOOP_STAGES) + f" | {'step':>7s}  ms (median per stage, batch 1)"
    lines = [f"closed loop: {r['scenario']}, {Path(r['perception']).stem} + {r['predictor']} + {r['planner']} planner,"
             f" {r['episodes']} episodes x {r['steps']} steps, {r['threads']} thread", head, "-" * len(head)]
    for p in PATHS:
        m = r["median_ms"][p]
        lines.append(f"{p:10s} | " + " ".join(f"{m[s]:7.1f}" for s in LOOP_STAGES) + f" | {m['step']:7.1f}")
    lines.append(f"step reference/fast: {r['speedup']:.2f}x")
    return "\n".join(lines)


def run_throughput_bench(perception: str, predictors=("hivt", "constant_velocity"), scenario: str = "Intersection",
                         episodes: int = 8, steps: int = 30, batch_envs: int = 4, seed: int = 2_000_000) -> dict:
    """Episodes per minute (wall and CPU) of one open-loop evaluation, 1 env vs ``batch_envs``."""
    from .runner import evaluate

    rows = {}
    with tempfile.TemporaryDirectory(prefix="bench-loop-") as tmp:
        for n in (1, batch_envs):
            wall, cpu = time.perf_counter(), time.process_time()
            evaluate([scenario], list(predictors), episodes=episodes, seed=seed, steps=steps, perception=perception,
                     out=Path(tmp) / f"batch{n}", progress=False, batch_envs=n)
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            rows[n] = {"episodes_per_min": episodes / wall * 60, "episodes_per_cpu_min": episodes / cpu * 60}
    return {"perception": perception, "predictors": list(predictors), "scenario": scenario, "episodes": episodes,
            "steps": steps, "batch_envs": batch_envs, "rows": rows,
            "speedup": rows[batch_envs]["episodes_per_min"] / rows[1]["episodes_per_min"],
            "cpu_speedup": rows[batch_envs]["episodes_per_cpu_min"] / rows[1]["episodes_per_cpu_min"]}


def format_throughput_bench(r: dict) -> str:
    lines = [f"open-loop evaluation: {r['scenario']}, {Path(r['perception']).stem} + {','.join(r['predictors'])},"
             f" {r['episodes']} episodes x {r['steps']} steps"]
    for n, row in r["rows"].items():
        lines.append(f"  {n:2d} env(s) at a time: {row['episodes_per_min']:6.1f} episodes/min, {row['episodes_per_cpu_min']:6.1f} per CPU min")
    lines.append(f"  batched/one at a time: {r['speedup']:.2f}x per minute, {r['cpu_speedup']:.2f}x per CPU minute")
    return "\n".join(lines)
