"""docs/figures/work_zones.png: the front cameras 25 m before a work zone of each kind, at the
default 160 x 96 (shown 3x, nearest neighbour) and at 800 x 450.

    .venv/bin/python examples/work_zone_figure.py [out.png]
"""

import sys
import warnings

import cv2
import numpy as np

from bevenv import work_zones as zoning
from bevenv.env import BevEnv


def front_views(kind: int, image_size: tuple[int, int]) -> np.ndarray:
    """CAM_FRONT_LEFT | CAM_FRONT | CAM_FRONT_RIGHT of an ego 25 m before the first zone of ``kind``."""
    env = BevEnv("Highway", ego="autopilot", work_zones=5.0, image_size=image_size, highway_config={"vehicles_count": 3})
    for seed in range(50):
        env.reset(seed=seed)
        zones = [z for z in env.work_zones if z.kind == kind]
        if zones:
            break
    zone = min(zones, key=lambda z: z.start)
    lane = env.simulator.road.network.get_lane(zone.lanes[0])
    beside = (*zone.lanes[0][:2], zone.lanes[0][2] + (1 if zone.lane_index == 0 else -1))  # the open lane next to it
    ego = env.simulator.vehicle
    ego.position = np.array(env.simulator.road.network.get_lane(beside).position(zone.start - 25.0, 0.0))
    ego.heading, ego.target_lane_index = lane.heading_at(zone.start), beside
    ego.on_state_update()
    obs, *_ = env.step(1)
    images = obs["cameras"]["images"]
    return np.concatenate([images[env.rig.names.index(n)] for n in ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT")], axis=1)


def main(out: str = "docs/figures/work_zones.png") -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows = []
        for kind in (zoning.CONES, zoning.BARRIERS):
            small = cv2.resize(front_views(kind, (160, 96)), None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
            large = cv2.resize(front_views(kind, (800, 450)), (small.shape[1], small.shape[1] * 450 // 2400), interpolation=cv2.INTER_AREA)
            rows += [small, large]
    cv2.imwrite(out, np.concatenate(rows, axis=0)[..., ::-1])
    print(f"wrote {out}")


if __name__ == "__main__":
    main(*sys.argv[1:])
