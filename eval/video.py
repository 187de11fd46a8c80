"""A video of one closed-loop episode: the camera mosaic beside the top-down panel with the
forecasts the planner used and the plan it chose.

Each frame is the scene at a decision: the six cameras (nuScenes layout) and, forward up,
the GT map, the agents with their 2 s histories, every forecast mode (the most probable
darker; already aged by the latency), the candidate ego rollouts (thin grey) and the chosen
one (thick green), with the step, speed, action and forecast age printed on top. Written as
an mp4 (OpenCV's ``mp4v``); where no mp4 encoder is available, as numbered PNG frames in a
folder beside it.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import cv2
import numpy as np

from ..agents.planners import LatencyBuffer, make_planner, parse_latency
from ..argtypes import seed as seed_arg
from ..env import BevEnv
from ..observation import agent_history, vector_map
from ..predictor import make_predictor
from ..render.topdown import camera_mosaic, compose, topdown_panel
from ..scenarios import get_scenario
from ..wrappers import ForecastingModule
from .closed_loop import NO_PREDICTOR, StepView, closed_loop_rollout

PANEL_SCALE = 8.0  # px per metre
FRAME_HEIGHT = 384
PLAN_COLOR = (30, 170, 60)
CANDIDATE_COLOR = (175, 175, 175)


def _px(xy: np.ndarray, x_range, y_range, scale: float) -> np.ndarray:
    """Ego-frame metres to fixed-point panel pixels (as the top-down panel draws them)."""
    px = np.stack([(xy[..., 0] - x_range[0]) * scale, (y_range[1] - xy[..., 1]) * scale], -1)
    return np.rint(px * 8).astype(np.int32)


def frame_image(view: StepView, env: BevEnv, scale: float = PANEL_SCALE, height: int = FRAME_HEIGHT) -> np.ndarray:
    """The RGB frame of one decision."""
    c = env.config
    obs = view.obs
    panel = topdown_panel(vector_map(obs) if "map" in obs else None, agent_history(obs), c.x_range, c.y_range, scale,
                          view.forecast)
    plan = view.plan
    if plan is not None:
        for k, cand in enumerate(plan.candidates):
            if k != plan.chosen:
                cv2.polylines(panel, [_px(np.vstack([[0.0, 0.0], cand]), c.x_range, c.y_range, scale)], False,
                              CANDIDATE_COLOR, 1, cv2.LINE_AA, 3)
        cv2.polylines(panel, [_px(np.vstack([[0.0, 0.0], plan.trajectory]), c.x_range, c.y_range, scale)], False,
                      PLAN_COLOR, 3, cv2.LINE_AA, 3)
    mosaic = camera_mosaic(obs["cameras"]["images"], env.rig.names)
    frame = compose(mosaic, panel, height=max(height, 2 * (mosaic.shape[0] // 2)))
    speed = float(np.linalg.norm(obs["agents"]["velocity"][0, -1]))
    label = plan.labels[plan.chosen] if plan is not None else str(view.action)
    age = "-" if view.age is None else f"{view.age * 100} ms"
    text = f"t={view.step / 10:4.1f}s  v={speed:4.1f} m/s  {label}  forecast age {age}"
    cv2.putText(frame, text, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 2, cv2.LINE_AA)
    cv2.putText(frame, text, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return frame


class _Writer:
    """mp4 through OpenCV, or numbered PNGs when no encoder opens."""

    def __init__(self, path: Path, fps: int):
        self.path, self.fps = path, fps
        self._video = None
        self._frames_dir: Path | None = None
        self.count = 0

    def write(self, rgb: np.ndarray) -> None:
        h, w = rgb.shape[:2]
        rgb = rgb[: h - h % 2, : w - w % 2]
        if self._video is None and self._frames_dir is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            video = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (rgb.shape[1], rgb.shape[0]))
            if video.isOpened():
                self._video = video
            else:
                self._frames_dir = self.path.with_suffix("")
                self._frames_dir.mkdir(parents=True, exist_ok=True)
        if self._video is not None:
            self._video.write(np.ascontiguousarray(rgb[..., ::-1]))
        else:
            cv2.imwrite(str(self._frames_dir / f"{self.count:05d}.png"), rgb[..., ::-1])
        self.count += 1

    def close(self) -> Path:
        if self._video is not None:
            self._video.release()
            return self.path
        return self._frames_dir if self._frames_dir is not None else self.path


def record_video(scenario: str, predictor: str = "lane_following", planner: str = "forecast", *, seed: int = 0,
                 steps: int = 150, latency="none", out: str | Path | None = None, fps: int = 10,
                 env_kwargs: dict | None = None, scale: float = PANEL_SCALE, height: int = FRAME_HEIGHT) -> tuple[Path, dict]:
    """Drive one closed-loop episode and write its video; returns the path and the episode's bookkeeping."""
    scenario = get_scenario(scenario).name
    plan = make_planner(planner)
    kwargs = dict(env_kwargs or {})
    kwargs["ego"] = "autopilot" if plan.autopilot else "agent"
    if plan.action_mode is not None:
        kwargs["action"] = plan.action_mode
    env = BevEnv(scenario, **kwargs)
    module = None
    if plan.uses_forecasts and predictor != NO_PREDICTOR:
        module = ForecastingModule.for_env(env, {predictor: make_predictor(predictor)})
    label = parse_latency(latency)
    out = Path(out) if out is not None else Path("runs/video") / f"{scenario}_{planner}_{predictor}_{label}_seed{seed}.mp4"
    writer = _Writer(out, fps)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, book = closed_loop_rollout(env, plan, module, predictor, LatencyBuffer(label), seed, steps,
                                      on_step=lambda view: writer.write(frame_image(view, env, scale, height)))
    env.close()
    book["frames"] = writer.count
    return writer.close(), book


def add_video_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``bevenv video``."""
    parser.add_argument("--scenario", default="Roundabout", help="a scenario name, e.g. Highway, Roundabout, Intersection")
    parser.add_argument("--predictor", default="lane_following", help="a registry name, or 'none'")
    parser.add_argument("--planner", default="forecast", help="a planner name (forecast, reference)")
    parser.add_argument("--seed", type=seed_arg, default=0)
    parser.add_argument("--steps", type=int, default=150, help="step limit (10 per second)")
    parser.add_argument("--latency", default="none", help="none, measured, or milliseconds (e.g. 300)")
    parser.add_argument("--fps", type=int, default=10)
    parser.add_argument("--out", default=None, help="the .mp4 to write (default runs/video/<scenario>_...mp4)")


def run_video_command(args) -> int:
    """Handler for ``bevenv video``."""
    path, book = record_video(args.scenario, args.predictor, args.planner, seed=args.seed, steps=args.steps,
                              latency=args.latency, out=args.out, fps=args.fps)
    print(f"{book['frames']} frames, episode ended by {book['end']} after {book['steps']} steps: {path}")
    return 0
