"""Simulator benchmark: ms per 10 Hz step of raw highway-env against bevenv.

All envs of one scenario are reset with the same seed and stepped in lock-step with the
same action, so they simulate the same traffic; each step is timed on its own and medians
are compared, which keeps the ratio honest on a noisy, shared machine. bevenv's step is the
whole of it (simulation with the neighbour index of :mod:`bevenv.neighbours`, history, GT
map, all cameras rendered); raw highway-env runs its own loops. :func:`run_traffic_bench`
does the same on Highway as the traffic grows. :func:`run_render_bench` times the camera
renderer alone on the same frames with plain boxes (the renderer before lamps), with lamps,
and with lamps and work zones.
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import dataclass, replace

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from ..camera import DEFAULT_IMAGE_SIZE, NUSCENES_LIKE_IMAGE_SIZE
from ..env import BevEnv, idle_action
from ..scenarios import SCENARIOS


@dataclass(frozen=True)
class SimBenchRow:
    scenario: str
    raw_ms: dict[str, float]  # by image size label: the raw twin of that run
    bevenv_ms: dict[str, float]
    render_ms: dict[str, float]
    raw_cpu_ms: dict[str, float]  # the same steps' thread CPU time (a busy machine's preemption left out)
    bevenv_cpu_ms: dict[str, float]

    def ratio(self, label: str) -> float:
        return self.bevenv_ms[label] / self.raw_ms[label]

    def cpu_ratio(self, label: str) -> float:
        return self.bevenv_cpu_ms[label] / self.raw_cpu_ms[label]


def _lockstep(envs: dict, steps: int, seed: int) -> dict[str, tuple[float, float, float, float]]:
    """Step envs side by side on the same traffic: median (step ms, render ms, sim ms, step
    thread CPU ms) per env (render and sim are NaN for raw highway-env, which has no such timings)."""
    action = idle_action(envs["raw"].action_space)
    times = {key: [] for key in envs}
    cpu = {key: [] for key in envs}
    render = {key: [] for key in envs}
    sim = {key: [] for key in envs}
    for env in envs.values():
        env.reset(seed=seed)
    episode = 0
    for _ in range(steps):
        done = False
        for key, env in envs.items():
            start, start_cpu = time.perf_counter(), time.thread_time()
            _, _, terminated, truncated, _ = env.step(action)
            times[key].append(time.perf_counter() - start)
            cpu[key].append(time.thread_time() - start_cpu)
            render[key].append(getattr(env, "last_timings", {}).get("render", np.nan))
            sim[key].append(getattr(env, "last_timings", {}).get("sim", np.nan))
            done |= terminated or truncated
        if done:  # keep the envs in lock-step: all restart together
            episode += 1
            for env in envs.values():
                env.reset(seed=seed + episode)
    return {key: (float(np.median(times[key])) * 1e3, float(np.median(render[key])), float(np.median(sim[key])),
                  float(np.median(cpu[key])) * 1e3) for key in envs}


def bench_scenario(name: str, steps: int, seed: int = 0, sizes: dict[str, tuple[int, int]] | None = None) -> SimBenchRow:
    """Each image size is timed against its own raw twin, so a big image's memory traffic
    never slows the small one down."""
    sizes = sizes or {"default": DEFAULT_IMAGE_SIZE, "nuscenes": NUSCENES_LIKE_IMAGE_SIZE}
    raw_ms, bev_ms, render_ms, raw_cpu, bev_cpu = {}, {}, {}, {}, {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for label, size in sizes.items():
            bev = BevEnv(name, image_size=size)
            raw = bev._make_simulator()  # the same highway-env config, bare
            med = _lockstep({"raw": raw, "bevenv": bev}, steps, seed)
            raw_ms[label], raw_cpu[label] = med["raw"][0], med["raw"][3]
            bev_ms[label], render_ms[label], _, bev_cpu[label] = med["bevenv"]
            bev.close()
    return SimBenchRow(scenario=name, raw_ms=raw_ms, bevenv_ms=bev_ms, render_ms=render_ms, raw_cpu_ms=raw_cpu, bevenv_cpu_ms=bev_cpu)


def run_sim_bench(scenarios: list[str] | None = None, steps: int = 200, seed: int = 0) -> list[SimBenchRow]:
    names = scenarios or list(SCENARIOS)
    return [bench_scenario(n, steps, seed) for n in tqdm(names, desc="bench", unit="scenario")]


def format_sim_bench(rows: list[SimBenchRow]) -> str:
    (w0, h0), (w1, h1) = DEFAULT_IMAGE_SIZE, NUSCENES_LIKE_IMAGE_SIZE
    head = (
        f"{'scenario':<13}{'raw ms':>8} | {'bevenv ' + f'{w0}x{h0}':>15}{'ratio':>7}{'render':>8} |"
        f" {'bevenv ' + f'{w1}x{h1}':>15}{'ratio':>7}{'render':>8}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r.scenario:<13}{r.raw_ms['default']:>8.2f} | {r.bevenv_ms['default']:>15.2f}{r.ratio('default'):>6.2f}x{r.render_ms['default']:>8.2f} |"
            f" {r.bevenv_ms['nuscenes']:>15.2f}{r.ratio('nuscenes'):>6.2f}x{r.render_ms['nuscenes']:>8.2f}"
        )
    lines.append("medians of per-step times (ms); each bevenv size stepped in lock-step with a raw highway-env twin")
    lines.append("on the same traffic (raw ms shown for the default-size pair); render = all cameras, ms")
    lines.append("ratios of the steps' thread CPU time (a busy machine's preemption left out): " + ", ".join(
        f"{r.scenario} {r.cpu_ratio('default'):.2f}x / {r.cpu_ratio('nuscenes'):.2f}x" for r in rows)
        + f"; load average {', '.join(f'{v:.1f}' for v in os.getloadavg())}")
    return "\n".join(lines)


TRAFFIC_COUNTS = (20, 50, 100)


@dataclass(frozen=True)
class TrafficBenchRow:
    vehicles: int
    raw_ms: float  # raw highway-env step
    bevenv_ms: float  # bevenv's whole step, cameras on
    sim_ms: float  # of which the (indexed) simulation
    render_ms: float

    @property
    def ratio(self) -> float:
        return self.bevenv_ms / self.raw_ms

    @property
    def sim_ratio(self) -> float:
        return self.sim_ms / self.raw_ms


def run_traffic_bench(counts=TRAFFIC_COUNTS, steps: int = 100, seed: int = 0) -> list[TrafficBenchRow]:
    """Highway with ``counts`` vehicles: bevenv (index on, default cameras) in lock-step with
    raw highway-env on the same traffic."""
    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for n in tqdm(counts, desc="bench traffic", unit="count"):
            bev = BevEnv("Highway", highway_config={"vehicles_count": int(n)})
            med = _lockstep({"raw": bev._make_simulator(), "bevenv": bev}, steps, seed)
            rows.append(TrafficBenchRow(int(n), med["raw"][0], med["bevenv"][0], med["bevenv"][2], med["bevenv"][1]))
            bev.close()
    return rows


def format_traffic_bench(rows: list[TrafficBenchRow]) -> str:
    (w, h) = DEFAULT_IMAGE_SIZE
    head = f"{'vehicles':>8} {'raw ms':>8} | {'bevenv ' + f'{w}x{h}':>15} {'ratio':>7} | {'of which sim':>12} {'sim/raw':>8} {'render':>8}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r.vehicles:>8d} {r.raw_ms:>8.2f} | {r.bevenv_ms:>15.2f} {r.ratio:>6.2f}x | {r.sim_ms:>12.2f} {r.sim_ratio:>7.2f}x {r.render_ms:>8.2f}")
    lines.append("Highway, medians of per-step times (ms); bevenv (neighbour index, cameras on) in lock-step with raw highway-env on the same traffic")
    return "\n".join(lines)


RENDER_VARIANTS = ("boxes", "lamps", "lamps+zones")
RENDER_BENCH_ZONES = 5.0  # zones per km: Highway's zones come into view often


@dataclass(frozen=True)
class RenderBenchRow:
    variant: str
    median_ms: float  # wall clock, all frames
    zone_median_ms: float  # wall clock, the frames with a work zone in view
    cpu_ms: float  # this thread's CPU time, all frames (a shared machine's preemption left out)
    zone_cpu_ms: float
    frames: int
    zone_frames: int


def run_render_bench(steps: int = 200, seed: int = 0) -> list[RenderBenchRow]:
    """Six views at the default size, Highway (ego on autopilot, work zones at
    RENDER_BENCH_ZONES per km): each frame rendered once per variant, in rotating order, by
    the env's own renderer on its own ground canvas: plain boxes without lamps (the renderer
    before lamps and zones), with lamps, and with lamps and the zones' drums and barriers."""
    env = BevEnv("Highway", ego="autopilot", work_zones=RENDER_BENCH_ZONES)
    times = {name: [] for name in RENDER_VARIANTS}
    cpu = {name: [] for name in RENDER_VARIANTS}
    in_view = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env.reset(seed=seed)
        action = idle_action(env.action_space)
        for step in range(steps):
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset(seed=seed + step + 1)
            state = env.world_state
            full = env._boxes(state)
            parts = env._zone_parts.xy
            vehicles = full.take(slice(0, len(full.xy) - len(parts)))
            variants = {"boxes": replace(vehicles, lamps=None), "lamps": vehicles, "lamps+zones": full}
            in_view.append(bool(len(parts)) and float(np.linalg.norm(parts - state.xy[0], axis=1).min()) < env.config.view_distance)
            for k in range(len(RENDER_VARIANTS)):
                name = RENDER_VARIANTS[(step + k) % len(RENDER_VARIANTS)]
                start, start_cpu = time.perf_counter(), time.thread_time()
                env._renderer.render(env._canvas, state.xy[0], state.heading[0], variants[name])
                times[name].append((time.perf_counter() - start) * 1e3)
                cpu[name].append((time.thread_time() - start_cpu) * 1e3)
    env.close()
    zoned = np.array(in_view)
    median = lambda v, rows: float(np.median(np.array(v)[rows])) if rows.any() else float("nan")
    every = np.ones(len(zoned), bool)
    return [RenderBenchRow(name, median(times[name], every), median(times[name], zoned), median(cpu[name], every), median(cpu[name], zoned),
                           len(zoned), int(zoned.sum())) for name in RENDER_VARIANTS]


def format_render_bench(rows: list[RenderBenchRow]) -> str:
    (w, h) = DEFAULT_IMAGE_SIZE
    base = rows[0]
    head = (f"{'six views ' + f'{w}x{h}':<16}{'wall ms':>9}{'ratio':>7} {'zone in view':>13}{'ratio':>7} |"
            f"{'CPU ms':>8}{'ratio':>7} {'zone in view':>13}{'ratio':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r.variant:<16}{r.median_ms:>9.2f}{r.median_ms / base.median_ms:>6.2f}x {r.zone_median_ms:>13.2f}{r.zone_median_ms / base.zone_median_ms:>6.2f}x |"
                     f"{r.cpu_ms:>8.2f}{r.cpu_ms / base.cpu_ms:>6.2f}x {r.zone_cpu_ms:>13.2f}{r.zone_cpu_ms / base.zone_cpu_ms:>6.2f}x")
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    lines.append(f"Highway, ego on autopilot, {RENDER_BENCH_ZONES:g} work zones per km; renderer alone, medians over {base.frames} frames "
                 f"({base.zone_frames} with a zone in view), variants in rotating order on the same frames; CPU ms: the thread's CPU time; load average {load}")
    return "\n".join(lines)
