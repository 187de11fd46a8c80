"""Simulator benchmark: ms per 10 Hz step of raw highway-env against bevenv.

All envs of one scenario are reset with the same seed and stepped in lock-step with the
same action, so they simulate the same traffic; each step is timed on its own and medians
are compared, which keeps the ratio honest on a noisy, shared machine.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from ..camera import DEFAULT_IMAGE_SIZE, NUSCENES_LIKE_IMAGE_SIZE
from ..env import BevEnv
from ..scenarios import SCENARIOS


@dataclass(frozen=True)
class SimBenchRow:
    scenario: str
    raw_ms: float
    bevenv_ms: dict[str, float]  # by image size label
    render_ms: dict[str, float]

    def ratio(self, label: str) -> float:
        return self.bevenv_ms[label] / self.raw_ms


def _idle_action(space: gym.Space):
    """A fixed, valid action: IDLE for meta-actions, zero for continuous control."""
    if isinstance(space, gym.spaces.Discrete):
        return 1
    return np.zeros(space.shape, space.dtype)


def bench_scenario(name: str, steps: int, seed: int = 0, sizes: dict[str, tuple[int, int]] | None = None) -> SimBenchRow:
    sizes = sizes or {"default": DEFAULT_IMAGE_SIZE, "nuscenes": NUSCENES_LIKE_IMAGE_SIZE}
    bev = {label: BevEnv(name, image_size=size) for label, size in sizes.items()}
    raw = next(iter(bev.values()))._make_simulator()  # the same highway-env config, bare
    envs = {"raw": raw, **bev}
    action = _idle_action(raw.action_space)
    times = {key: [] for key in envs}
    render = {label: [] for label in bev}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for env in envs.values():
            env.reset(seed=seed)
        episode = 0
        for _ in range(steps):
            done = False
            for key, env in envs.items():
                start = time.perf_counter()
                _, _, terminated, truncated, _ = env.step(action)
                times[key].append(time.perf_counter() - start)
                if key in render:
                    render[key].append(env.last_timings["render"])
                done |= terminated or truncated
            if done:  # keep the envs in lock-step: all restart together
                episode += 1
                for env in envs.values():
                    env.reset(seed=seed + episode)
    med = {key: float(np.median(v)) * 1e3 for key, v in times.items()}
    return SimBenchRow(
        scenario=name,
        raw_ms=med["raw"],
        bevenv_ms={label: med[label] for label in bev},
        render_ms={label: float(np.median(v)) for label, v in render.items()},
    )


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
            f"{r.scenario:<13}{r.raw_ms:>8.2f} | {r.bevenv_ms['default']:>15.2f}{r.ratio('default'):>6.2f}x{r.render_ms['default']:>8.2f} |"
            f" {r.bevenv_ms['nuscenes']:>15.2f}{r.ratio('nuscenes'):>6.2f}x{r.render_ms['nuscenes']:>8.2f}"
        )
    lines.append("medians of per-step times (ms), all envs stepped in lock-step on the same traffic; render = six views")
    return "\n".join(lines)
