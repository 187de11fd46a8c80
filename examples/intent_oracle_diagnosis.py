"""Where lane following's K=1 error comes from: branch choice or speed (docs/world.md).

    .venv/bin/python examples/intent_oracle_diagnosis.py Roundabout 10 2000000

For every target with its full 2 s history and 3 s future (ego on autopilot, GT map), with
lane following's six modes: the *true branch* is the mode whose path (speed ignored) lies
nearest the true future (mean distance of the true positions to its polyline, extended 30 m
straight). Prints K=1 FDE of lane following and of intent_oracle, of the true branch at lane
following's speed, the true end point's distance from that branch (true speed), both minFDE_6,
K=1 FDE where brake lights are on and off, two ablations (lane following's first mode at constant
speed; the oracle with the brake lights hidden),
how often each first mode is on the true branch (all its points within 1.5 m of it), and how
often the target signals.
"""

import sys
import warnings

import numpy as np

from bevenv import frames
from bevenv.agents.predictors.intent_oracle import IntentOraclePredictor, cue_distances, first_mode_retimed, promote_signalled
from bevenv.agents.predictors.kinematic import motion_state, target_rows
from bevenv.agents.predictors.lane_following import LaneFollowingPredictor
from bevenv.env import BevEnv
from bevenv.observation import agent_history
from bevenv.types import FUTURE_STEPS
from bevenv.world import WorldState
from bevenv.wrappers import ForecastingModule

SAME_BRANCH_M = 1.5


def polyline_distance(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Distance of each point (n, 2) to a polyline (m, 2)."""
    a, ab = polyline[:-1], np.diff(polyline, axis=0)
    t = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab ** 2).sum(-1), 1e-9)[None], 0.0, 1.0)
    return np.linalg.norm(points[:, None] - (a[None] + t[..., None] * ab[None]), axis=-1).min(axis=1)


def mode_path(start: np.ndarray, mode: np.ndarray, extra: float = 30.0) -> np.ndarray:
    path = np.vstack([start, mode])
    d = path[-1] - path[-2]
    return np.vstack([path, path[-1] + d / max(np.linalg.norm(d), 1e-6) * extra])


def episode_samples(scenario: str, seed: int) -> list[dict]:
    env = BevEnv(scenario, ego="autopilot", image_size=(32, 16))
    module = ForecastingModule.for_env(env, {"lf": LaneFollowingPredictor(), "oracle": IntentOraclePredictor()})
    obs, info = env.reset(seed=seed)
    module.reset()
    steps = []
    while True:
        state = WorldState.from_dict(info["world_state"])
        steps.append((state, module(obs, state).forecasts, agent_history(obs)))
        obs, _, terminated, truncated, info = env.step(1)
        if terminated or truncated:
            break
    rows = []
    for t in range(len(steps) - FUTURE_STEPS):
        state, forecasts, history = steps[t]
        lf, oracle = forecasts["lf"], forecasts["oracle"]
        # Ablations: lane following's first mode at constant speed (no cue), and the oracle with
        # the brake lights hidden (indicators only, constant speed).
        motion = motion_state(history, target_rows(history, lf.track_ids))
        steady = cue_distances(motion.speed, np.zeros(len(lf.track_ids), bool), motion.lag)
        lf_steady = first_mode_retimed(lf, motion.xy, motion.yaw, steady)
        signals = state.signal[np.maximum(state.index_of(lf.track_ids), 0)]
        indicators_only = first_mode_retimed(promote_signalled(lf, signals, motion.xy, motion.yaw), motion.xy, motion.yaw, steady)
        to_ego = frames.world_to_ego_matrix(state.xy[0], state.heading[0])
        for i, tid in enumerate(lf.track_ids):
            h = int(np.flatnonzero(history.track_ids == tid)[0])
            future = [s.index_of(np.array([tid]))[0] for s, _, _ in steps[t + 1 : t + 1 + FUTURE_STEPS]]
            if not history.valid[h].all() or min(future) < 0:
                continue
            truth = frames.apply(to_ego, np.array([s.xy[r] for (s, _, _), r in zip(steps[t + 1 :], future)]))
            paths = [mode_path(history.xy[h, -1], m) for m in lf.trajectories[i]]
            branch = int(np.argmin([polyline_distance(truth, p).mean() for p in paths]))
            on_branch = lambda mode: bool(polyline_distance(mode, paths[branch]).max() < SAME_BRANCH_M)
            fde = np.linalg.norm(lf.trajectories[i, :, -1] - truth[-1], axis=-1)
            row = state.index_of(np.array([tid]))[0]
            oracle_fde = np.linalg.norm(oracle.trajectories[i, :, -1] - truth[-1], axis=-1)
            rows.append({"lf": fde[0], "oracle": oracle_fde[0],
                         "lf_steady": np.linalg.norm(lf_steady.trajectories[i, 0, -1] - truth[-1]),
                         "indicators_only": np.linalg.norm(indicators_only.trajectories[i, 0, -1] - truth[-1]), "min6": fde.min(), "oracle_min6": oracle_fde.min(),
                         "branch_lf_speed": fde[branch], "branch_true_speed": polyline_distance(truth[-1:], paths[branch])[0],
                         "lf_on_branch": on_branch(lf.trajectories[i, 0]), "oracle_on_branch": on_branch(oracle.trajectories[i, 0]),
                         "signal": state.signal[row] > 0, "braking": bool(state.braking[row])})
    return rows


def main(scenario: str, episodes: str, first_seed: str) -> None:
    warnings.simplefilter("ignore")
    rows = [r for e in range(int(episodes)) for r in episode_samples(scenario, int(first_seed) + e)]
    a = {k: np.array([r[k] for r in rows], float) for k in rows[0]}
    lf = a["lf"].mean()
    change = lambda v: f"{v:.3f} ({100 * (v / lf - 1):+.1f} %)"
    wrong, signal = a["lf_on_branch"] == 0, a["signal"] == 1
    print(f"{scenario}, seeds {first_seed}+{episodes}: {len(rows)} samples")
    print(f"K=1 FDE: lane following {lf:.3f}, intent_oracle {change(a['oracle'].mean())}")
    print(f"  ablations: lane following at constant speed {change(a['lf_steady'].mean())}, "
          f"intent_oracle without brake lights (constant speed) {change(a['indicators_only'].mean())}")
    print(f"true branch at lane following's speed {change(a['branch_lf_speed'].mean())}, at the true speed {a['branch_true_speed'].mean():.3f}")
    print(f"minFDE_6: lane following {a['min6'].mean():.3f}, intent_oracle {a['oracle_min6'].mean():.3f} ({100 * (a['oracle_min6'].mean() / a['min6'].mean() - 1):+.1f} %)")
    braking = a["braking"] == 1
    print(f"K=1 FDE where the brake lights are on ({braking.mean():.3f} of samples): lane following {a['lf'][braking].mean():.3f}, intent_oracle {a['oracle'][braking].mean():.3f}; "
          f"off: {a['lf'][~braking].mean():.3f}, {a['oracle'][~braking].mean():.3f}")
    print(f"first mode on the true branch: lane following {a['lf_on_branch'].mean():.3f}, intent_oracle {a['oracle_on_branch'].mean():.3f}")
    print(f"wrong branch: {wrong.mean():.3f} of samples, {a['lf'][wrong].sum() / a['lf'].sum():.3f} of the K=1 error, signalling in {signal[wrong].mean():.3f}")
    print(f"signalling: {signal.mean():.3f} of samples; on the true branch there: lane following {a['lf_on_branch'][signal].mean():.3f}, "
          f"intent_oracle {a['oracle_on_branch'][signal].mean():.3f}; braking: {a['braking'].mean():.3f}")


if __name__ == "__main__":
    main(*sys.argv[1:])
