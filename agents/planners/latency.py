"""Latency-aware forecasts: the planner sees each forecast only once the stack has produced it.

A forecast made from the observation at step ``t`` by a stack that took ``L`` ms is released
at step ``t + ceil(L / 100 ms)`` (whole 10 Hz steps, rounded up; ``L = 0`` releases it at
once). At step ``t'`` the planner gets the newest released forecast, moved into the
current ego frame (the ego drove on meanwhile; :func:`bevenv.frames.relative_pose`) and
shifted in time by its age ``a = t' - t`` steps: the first ``a`` steps are dropped and the
tail is continued at each mode's last velocity, so it still spans 30 steps from now. A
forecast older than its own horizon is dropped. Agents that appeared after ``t`` are
simply not in it, as in a real stack.

Latency modes (:func:`parse_latency`): ``"none"`` (0 ms, the idealised loop),
``"measured"`` (the module's encode + decode + predict milliseconds, measured each step,
so not byte-deterministic), or a fixed number of milliseconds (``"300"`` or 300).

By default the stack is pipelined (a forecast is started every step, however long each
takes). ``sequential=True`` models a stack that can run one forecast at a time: it starts
the next only when the previous is out, so a slow stack also updates less often.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ... import frames
from ...types import STEP_SECONDS, Forecast

STEP_MS = STEP_SECONDS * 1e3


def parse_latency(mode) -> str:
    """Canonical label: "none", "measured" or "<ms>ms" (e.g. "300ms")."""
    if isinstance(mode, (int, float)) and not isinstance(mode, bool):
        value = float(mode)
    else:
        text = str(mode).strip().lower()
        if text in ("none", "0", "0ms", "off"):
            return "none"
        if text == "measured":
            return "measured"
        try:
            value = float(text.removesuffix("ms"))
        except ValueError:
            raise ValueError(f"latency must be 'none', 'measured' or milliseconds like 300; got {mode!r}") from None
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"a fixed latency must be a finite number of ms >= 0; got {mode!r}")
    return "none" if value == 0 else f"{value:g}ms"


def latency_steps(ms: float) -> int:
    """Whole 10 Hz steps a forecast that took ``ms`` waits before release (rounded up)."""
    return max(0, math.ceil(float(ms) / STEP_MS - 1e-9))


def age_forecast(forecast: Forecast, made_pose: np.ndarray, now_pose: np.ndarray, age: int) -> Forecast | None:
    """A forecast made ``age`` steps ago at world pose ``made_pose``, as seen from ``now_pose``."""
    traj = np.asarray(forecast.trajectories, np.float64)
    t_steps = traj.shape[2] if traj.ndim == 4 else 0
    if age >= t_steps and len(traj):
        return None
    if age > 0 and len(traj):
        moved = frames.apply(frames.relative_pose(np.asarray(made_pose), np.asarray(now_pose)), traj)
        last, prev = moved[:, :, -1], moved[:, :, -2] if t_steps > 1 else moved[:, :, -1]
        tail = last[:, :, None] + (last - prev)[:, :, None] * np.arange(1, age + 1)[None, None, :, None]
        traj = np.concatenate([moved[:, :, age:], tail], axis=2)
    elif len(traj):
        traj = frames.apply(frames.relative_pose(np.asarray(made_pose), np.asarray(now_pose)), traj)
    return Forecast(np.asarray(forecast.track_ids), traj.astype(np.float32), np.asarray(forecast.probabilities))


@dataclass
class _Pending:
    step: int
    release: int
    forecast: Forecast
    pose: np.ndarray
    latency_ms: float


class LatencyBuffer:
    """Holds forecasts until their release step; hands out the newest released one, aged."""

    def __init__(self, mode="none", sequential: bool = False):
        self.mode = parse_latency(mode)
        self.sequential = sequential
        self.reset()

    @property
    def fixed_ms(self) -> float | None:
        if self.mode == "none":
            return 0.0
        if self.mode == "measured":
            return None
        return float(self.mode.removesuffix("ms"))

    def reset(self) -> None:
        self._pending: deque[_Pending] = deque()
        self._current: _Pending | None = None
        self._busy_until = -1
        self.last_age: int | None = None  # steps: how stale the last handed-out forecast was

    def ready(self, step: int) -> bool:
        """Whether the stack may start a forecast at ``step`` (always, unless sequential and busy)."""
        return not self.sequential or step >= self._busy_until

    def push(self, step: int, forecast: Forecast, ego_pose: np.ndarray, measured_ms: float = 0.0) -> int:
        """Queue the forecast made from the observation at ``step``; return its release step."""
        fixed = self.fixed_ms
        ms = float(measured_ms) if fixed is None else fixed
        release = step + latency_steps(ms)
        self._pending.append(_Pending(step, release, forecast, np.asarray(ego_pose, np.float64).copy(), ms))
        self._busy_until = max(release, step + 1)
        return release

    def latest(self, step: int, ego_pose: np.ndarray) -> Forecast | None:
        """The newest forecast released by ``step``, in the ego frame at ``ego_pose`` and aged."""
        while self._pending and self._pending[0].release <= step:
            p = self._pending.popleft()
            if self._current is None or p.step > self._current.step:
                self._current = p
        keep = [p for p in self._pending]
        for p in keep:  # with measured latencies a later forecast may overtake an earlier one
            if p.release <= step and (self._current is None or p.step > self._current.step):
                self._current = p
        self._pending = deque(p for p in keep if p.release > step)
        if self._current is None:
            self.last_age = None
            return None
        age = step - self._current.step
        out = age_forecast(self._current.forecast, self._current.pose, ego_pose, age)
        self.last_age = age if out is not None else None
        return out
