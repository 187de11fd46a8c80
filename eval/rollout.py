"""Short closed-loop rollouts: the ego keeps its lane and speed (highway-env's IDLE
meta-action), and each episode reports what the observation held and what each stage cost.
A mosaic figure of the first episode of each scenario is written beside the table."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..env import BevEnv, idle_action
from ..scenarios import SCENARIOS

FIGURE_STEP = 20  # the mosaic shows the scene 2 s into the episode


@dataclass(frozen=True)
class RolloutRow:
    scenario: str
    episodes: int
    steps: float  # mean steps per episode
    crash_rate: float
    agents: float  # mean agents in the history per step (ego included)
    map_elements: float
    stage_ms: dict[str, float]  # median per stage


def run_rollouts(scenarios: list[str] | None, episodes: int, steps: int, seed: int, out_dir: Path) -> list[RolloutRow]:
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in tqdm(scenarios or list(SCENARIOS), desc="rollout", unit="scenario"):
        env = BevEnv(name, render_mode="rgb_array")
        action = idle_action(env.action_space)
        lengths, crashes, agents, elements, stages = [], [], [], [], {}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for ep in range(episodes):
                obs, _ = env.reset(seed=seed + ep)
                crashed = False
                for t in range(steps):
                    obs, _, terminated, truncated, info = env.step(action)
                    agents.append(int((obs["agents"]["track_ids"] >= 0).sum()))
                    elements.append(int(obs["map"]["mask"].sum()))
                    for stage, ms in env.last_timings.items():
                        stages.setdefault(stage, []).append(ms)
                    crashed |= bool(info.get("crashed", False))
                    if ep == 0 and t + 1 == FIGURE_STEP:
                        cv2.imwrite(str(out_dir / f"{name}.png"), env.render()[..., ::-1])
                    if terminated or truncated:
                        break
                lengths.append(t + 1)
                crashes.append(crashed)
        env.close()
        rows.append(RolloutRow(
            scenario=name, episodes=episodes, steps=float(np.mean(lengths)), crash_rate=float(np.mean(crashes)),
            agents=float(np.mean(agents)), map_elements=float(np.mean(elements)),
            stage_ms={k: float(np.median(v)) for k, v in stages.items()},
        ))
    return rows


def format_rollout(rows: list[RolloutRow]) -> str:
    stages = list(rows[0].stage_ms) if rows else []
    head = f"{'scenario':<13}{'episodes':>9}{'steps':>7}{'crash':>7}{'agents':>8}{'map el.':>8}" + "".join(f"{s + ' ms':>11}" for s in stages)
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r.scenario:<13}{r.episodes:>9}{r.steps:>7.1f}{r.crash_rate:>7.2f}{r.agents:>8.1f}{r.map_elements:>8.1f}"
            + "".join(f"{r.stage_ms[s]:>11.2f}" for s in stages)
        )
    return "\n".join(lines)
