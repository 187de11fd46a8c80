"""Does traffic keep moving around work zones? One JSON line per episode.

    .venv/bin/python examples/work_zone_traffic.py Town 0 10          # the scenario's default rate
    .venv/bin/python examples/work_zone_traffic.py Town 0 10 --rate 0  # the same seeds without zones

Per episode (ego on autopilot): the zones placed; whether anyone crashed next to a closure;
the longest time any driver stood (< 0.5 m/s) at the head of a closed lane (closure within
15 m); the longest time traffic was frozen (more than half of all vehicles standing); how
long the ego was within 40 m of a zone.
"""

import argparse
import json
import warnings

import numpy as np

from bevenv import work_zones as zoning
from bevenv.env import BevEnv


def episode(env: BevEnv, seed: int, steps: int) -> dict:
    env.reset(seed=seed)
    road, ego = env.simulator.road, env.simulator.vehicle
    parts = zoning.ZoneParts.concat([zoning.zone_parts(z, road.network) for z in env.work_zones]).xy
    standing: dict = {}
    longest_standing = frozen = longest_frozen = near = crashes = 0
    for step in range(steps):
        _, _, terminated, truncated, _ = env.step(1)
        others = [v for v in road.vehicles if v is not ego]
        blocks = np.array([o.position for o in road.objects if isinstance(o, zoning.ClosureBlock)]).reshape(-1, 2)
        frozen = frozen + 1 if others and np.mean([v.speed < 0.5 for v in others]) > 0.5 else 0
        longest_frozen = max(longest_frozen, frozen)
        for v in others:
            gap = zoning.closure_gap(v) if getattr(v, "zone_aware", False) else None
            standing[v] = standing.get(v, 0) + 1 if gap is not None and gap < 15.0 and v.speed < 0.5 else 0
            longest_standing = max(longest_standing, standing[v])
            crashes += bool(v.crashed and len(blocks) and np.linalg.norm(blocks - v.position, axis=1).min() < 6.0)
        near += bool(len(parts) and np.linalg.norm(parts - ego.position, axis=1).min() < 40.0)
        if terminated or truncated:
            break
    return {"seed": seed, "zones": len(env.work_zones), "steps": step + 1, "crash_steps_near_closures": crashes,
            "longest_standing_s": longest_standing / 10, "longest_frozen_s": longest_frozen / 10, "ego_near_zone_s": near / 10}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario")
    parser.add_argument("first_seed", type=int)
    parser.add_argument("episodes", type=int)
    parser.add_argument("--rate", type=float, default=None, help="work zones per km (default: the scenario's)")
    parser.add_argument("--steps", type=int, default=600)
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    env = BevEnv(args.scenario, ego="autopilot", image_size=(32, 16), work_zones=args.rate)
    for seed in range(args.first_seed, args.first_seed + args.episodes):
        print(json.dumps(episode(env, seed, args.steps)), flush=True)


if __name__ == "__main__":
    main()
