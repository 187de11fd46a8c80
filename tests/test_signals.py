"""Turn indicators and brake lights: the ground truth, and lamps the cameras can see."""

import numpy as np
import pytest

from bevenv import signals
from bevenv.camera import CameraRig
from bevenv.env import BevEnv
from bevenv.render.cameras import Boxes, CameraRenderer
from bevenv.render.ground import GroundCanvas
from bevenv.render.lamps import BRAKE_LIT, INDICATOR, lamp_pixels
from bevenv.gt_map import RoadGeometry

ALWAYS = dict(signal_never_fraction=0.0, signal_late_fraction=0.0)


def _env(scenario, **kw):
    return BevEnv(scenario, cameras=["CAM_FRONT"], image_size=(32, 32), **kw)


def test_lane_change_is_signalled_from_the_decision_until_done():
    env = _env("Highway", **ALWAYS, highway_config={"vehicles_count": 1})
    env.reset(seed=0)
    assert env.world_state.signal[0] == signals.NONE
    lane = env.simulator.vehicle.lane_index[2]
    env.step(0)  # LANE_LEFT: the ego commits to the lane on its left
    assert env.simulator.vehicle.target_lane_index[2] == lane - 1
    seen = [env.world_state.signal[0]]
    for _ in range(40):
        env.step(1)
        seen.append(env.world_state.signal[0])
    assert seen[0] == signals.LEFT
    assert seen[-1] == signals.NONE  # the change is done and the indicator is off
    on = np.flatnonzero(np.array(seen) == signals.LEFT)
    assert np.array_equal(on, np.arange(len(on)))  # one unbroken stretch from the decision


def test_roundabout_exits_are_right_turns_signalled_ahead():
    # The ring turns counter-clockwise on highway-env's screen: leaving it is a right turn.
    env = _env("Roundabout", ego="autopilot", **ALWAYS)
    turns, signalled = [], []
    for seed in (0, 1):
        env.reset(seed=seed)
        for _ in range(60):
            s = env.world_state
            turns += s.next_turn.tolist()
            signalled += s.signal[s.next_turn != signals.NONE].tolist()
            env.step(1)
    assert signals.RIGHT in turns and signals.LEFT not in turns
    assert signals.RIGHT in signalled


def test_never_signalling_drivers_keep_their_intent():
    env = _env("Intersection", ego="autopilot", signal_never_fraction=1.0, signal_late_fraction=0.0)
    env.reset(seed=0)
    turns = []
    for _ in range(40):
        s = env.world_state
        assert (s.signal == signals.NONE).all() and not s.indicator_lit.any()
        turns += s.next_turn.tolist()
        env.step(1)
    assert set(turns) >= {signals.LEFT, signals.RIGHT}  # the routes still turn


def test_indicators_blink_at_one_and_a_half_hertz_from_switch_on():
    env = _env("Highway", **ALWAYS, highway_config={"vehicles_count": 1})
    env.reset(seed=0)
    env.step(0)
    lit = []
    while env.world_state.signal[0] == signals.LEFT:
        lit.append(bool(env.world_state.indicator_lit[0]))
        env.step(1)
    # Lit for the first half of every 1 / 1.5 s: at 10 Hz, steps 0-3 on, 4-6 off, 7-9 on, ...
    t = np.arange(len(lit)) * 0.1
    assert len(lit) >= 10
    np.testing.assert_array_equal(lit, (t * 1.5) % 1.0 < 0.5)


def test_brake_lights_follow_the_deceleration():
    env = _env("Highway", ego="autopilot", brake_threshold=1.0)
    env.reset(seed=3)
    for _ in range(30):
        env.step(1)
        s = env.world_state
        vehicles = [env.simulator.vehicle] + sorted([v for v in env.simulator.road.vehicles if v is not env.simulator.vehicle], key=env._tracks)
        accel = np.array([v.action["acceleration"] for v in vehicles])
        speed = np.array([v.speed for v in vehicles])
        np.testing.assert_array_equal(s.braking, (accel < -1.0) | ((np.abs(speed) < 0.3) & (accel <= 0)))


def test_driver_styles_repeat_with_the_seed():
    def run():
        env = _env("Intersection", ego="autopilot")
        env.reset(seed=5)
        out = []
        for _ in range(30):
            s = env.world_state
            out.append(np.c_[s.track_ids, s.signal, s.indicator_lit, s.braking, s.next_turn])
            env.step(1)
        return np.concatenate(out)

    np.testing.assert_array_equal(run(), run())


@pytest.mark.parametrize("option, value, words", [
    ("signal_lead_time", -1.0, "signal_lead_time must be a finite number >= 0"),
    ("signal_never_fraction", 1.5, "signal_never_fraction must be a fraction in [0, 1]"),
    ("signal_late_fraction", "0.2", "signal_late_fraction must be a fraction in [0, 1]"),
    ("brake_threshold", float("nan"), "brake_threshold must be a finite number >= 0"),
])
def test_bad_signal_options_are_named(option, value, words):
    with pytest.raises(ValueError, match=words.replace("[", r"\[").replace("]", r"\]")):
        BevEnv("Highway", **{option: value})


def _lit_pixels(size, camera, ego_box_xy, yaw, lamps, colour):
    geo = RoadGeometry.from_network(_straight_road())
    canvas = GroundCanvas(geo)
    ego = np.array([0.0, 0.0])
    canvas.update(ego)
    rig = CameraRig(image_size=size).select([camera])
    box = Boxes(np.array([ego_box_xy], float), np.array([yaw]), np.array([5.0]), np.array([2.0]), np.array([1.5]),
                np.array([(60, 110, 200)], np.uint8), lamps=np.array([lamps]))
    images, _ = CameraRenderer(rig).render(canvas, ego, 0.0, box)
    return int((np.abs(images[0].astype(int) - colour).max(axis=-1) == 0).sum())


def _straight_road():
    from highway_env.road.lane import LineType, StraightLane
    from highway_env.road.road import RoadNetwork
    net = RoadNetwork()
    net.add_lane("a", "b", StraightLane([-200, 0], [200, 0], line_types=(LineType.CONTINUOUS_LINE, LineType.CONTINUOUS_LINE), width=8.0))
    return net


@pytest.mark.parametrize("camera, distance", [("CAM_FRONT", 20.0), ("CAM_BACK", 20.0), ("CAM_FRONT", 40.0)])
def test_a_lit_lamp_covers_a_whole_pixel_at_the_default_size(camera, distance):
    # The ego sits at the origin heading +x (ego frame: forward is +y). A car `distance`
    # ahead drives away (its rear lamps face the front camera); one behind drives towards
    # the ego (its front indicators face the back camera).
    ahead = camera == "CAM_FRONT"
    xy, yaw = ((0.0, distance), np.pi / 2) if ahead else ((0.0, -distance - 1.0), np.pi / 2)
    if ahead:
        assert _lit_pixels((160, 96), camera, xy, yaw, (False, False, True), BRAKE_LIT) >= 1
        assert _lit_pixels((160, 96), camera, xy, yaw, (True, False, False), INDICATOR) >= 1
        assert _lit_pixels((160, 96), camera, xy, yaw, (False, False, False), INDICATOR) == 0
    else:
        assert _lit_pixels((160, 96), camera, xy, yaw, (False, True, False), INDICATOR) >= 1
        assert _lit_pixels((160, 96), camera, xy, yaw, (False, False, True), BRAKE_LIT) == 0  # its rear is turned away


def test_lamp_pixel_sizes_are_the_pinhole_ones():
    # 0.25 m wide at 20 m through f = 114.3 px: 1.43 px.
    w, h = lamp_pixels(20.0, 114.3)
    assert abs(w - 1.429) < 1e-3 and abs(h - 1.143) < 1e-3
