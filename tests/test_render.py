import gymnasium as gym
import numpy as np

import pytest

from bevenv.camera import CameraRig, project
from bevenv.observation import vector_map
from bevenv.render import palette
from bevenv.render.cameras import Boxes, CameraRenderer, clip_near
from bevenv.render.ground import GroundCanvas
from bevenv.types import MapClass

from bevenv.gt_map import RoadGeometry


@pytest.fixture
def scene(two_lane_road):
    """Render the two-lane road from an ego at (50, 2) heading +x, with the given boxes."""
    def render(boxes=None, size=(320, 180), depth=True):
        return _scene(two_lane_road(), boxes, size, depth)
    return render


def _scene(network, boxes, size, depth):
    geo = RoadGeometry.from_network(network)
    canvas = GroundCanvas(geo)
    ego = np.array([50.0, 2.0])
    canvas.update(ego)
    rig = CameraRig(image_size=size)
    r = CameraRenderer(rig, depth=depth)
    empty = Boxes(*(np.zeros((0,) + s) for s in ((2,), (), (), (), ())), np.zeros((0, 3), np.uint8))
    return r, r.render(canvas, ego, 0.0, boxes or empty)


def _box(x, y, color, yaw=np.pi / 2):
    return Boxes(np.array([[x, y]], float), np.array([yaw]), np.array([5.0]), np.array([2.0]), np.array([1.5]), np.array([color], np.uint8))


def _merge(*bs):
    return Boxes(*(np.concatenate([getattr(b, f) for b in bs]) for f in ("xy", "yaw", "length", "width", "height", "colors")))


def test_ground_depth_matches_geometry(scene):
    r, (images, depth) = scene()
    K, E = r.intrinsics[0], r.cam_to_ego[0]
    # A ground point 10 m ahead of the front camera: its pixel's depth is 10 m.
    cam = E[:3, 3]
    px, z = project(np.array([cam[0], cam[1] + 10.0, 0.0]), K, E)
    u, v = np.rint(px).astype(int)
    assert abs(depth[0, v, u] - z) < 0.3
    assert (depth[0, : int(K[1, 2])] == 0).all()  # sky above the horizon has no depth


def test_projected_map_lands_on_its_marking():
    """GT map points projected with the observation's calibration hit their paint."""
    env = gym.make("bevenv/Highway-v0", image_size=(480, 270), depth=True, highway_config={"vehicles_count": 1})
    obs, _ = env.reset(seed=0)
    vm = vector_map(obs)
    images, depth = obs["cameras"]["images"], obs["cameras"]["depth"]
    hits = {MapClass.CENTERLINE: [], MapClass.DIVIDER: [], MapClass.BOUNDARY: []}
    for k in range(len(images)):
        K, E = obs["cameras"]["intrinsics"][k], obs["cameras"]["cam_to_ego"][k]
        for cls in hits:
            pts = vm.of_class(cls).reshape(-1, 2)
            px, z = project(np.c_[pts, np.zeros(len(pts))], K, E)
            ok = (z > 4) & (z < 25) & (px[:, 0] >= 2) & (px[:, 0] < 478) & (px[:, 1] >= 2) & (px[:, 1] < 268)
            for (u, v), zz in zip(np.rint(px[ok]).astype(int), z[ok]):
                if abs(depth[k, v, u] - zz) > 1.0:
                    continue  # hidden behind a vehicle
                patch = images[k, v - 1 : v + 2, u - 1 : u + 2].reshape(-1, 3).astype(int)
                paint = (patch.min(axis=1) > 150).any()
                asphalt = (np.abs(patch - palette.ASPHALT).max(axis=1) < 25).any()
                hits[cls].append((paint, asphalt))
    centre = np.array(hits[MapClass.CENTERLINE])
    divider = np.array(hits[MapClass.DIVIDER])
    boundary = np.array(hits[MapClass.BOUNDARY])
    assert len(centre) > 20 and len(divider) > 20 and len(boundary) > 20
    assert centre[:, 1].mean() > 0.95 and centre[:, 0].mean() < 0.1  # lane centres: bare asphalt
    assert divider[:, 0].mean() > 0.4  # dashed: 3 m of paint in every 6 m
    assert boundary[:, 0].mean() > 0.9  # highway edges carry a solid line
    env.close()


def test_box_behind_camera_draws_nothing_and_straddling_box_is_clipped(scene):
    _, (base, _) = scene()
    _, (behind, _) = scene(_box(0.0, -3.0, (255, 0, 0)))  # inside the back half, behind CAM_FRONT
    np.testing.assert_array_equal(behind[0], base[0])
    # A box reaching from behind the front camera to 3 m ahead fills the bottom of its view
    # and puts nothing above the horizon on the far side (no mirrored copy).
    _, (near, _) = scene(_box(0.0, 2.5, (255, 0, 0)))
    assert (np.abs(near[0, -5:].astype(int) - (255 * 0.9, 0, 0)).max(axis=-1) < 40).mean() > 0.5
    q = clip_near(np.array([[0, 0, -1.0], [1, 0, -1.0], [1, 0, 5.0], [0, 0, 5.0]]))
    assert (q[:, 2] >= 0.1 - 1e-9).all() and len(q) == 4


def test_nearer_box_occludes_farther_one(scene):
    _, (images, depth) = scene(_merge(_box(0.0, 25.0, (0, 0, 255)), _box(0.0, 12.0, (255, 0, 0))))
    img = images[0]
    h, w = img.shape[:2]
    u, v = w // 2, h // 2 + 10  # 10 rows below the horizon: under both boxes' roofs
    assert img[v, u, 0] > 150 and img[v, u, 2] < 80  # red (near) in front of blue (far)
    assert abs(depth[0, v, u] - 8.5) < 0.05  # the near box's rear face: y = 9.5 m, camera at y = 1 m


def test_depth_is_exact_on_a_box_face(scene):
    _, (_, depth) = scene(_box(0.0, 12.0, (255, 0, 0)))
    h, w = depth.shape[1:]
    # Rear face of a 5 m box centred 12 m ahead: y = 9.5 m; the front camera sits at y = 1.
    assert abs(depth[0, h // 2 + 10, w // 2] - 8.5) < 0.05
