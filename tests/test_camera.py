import numpy as np
import pytest

from bevenv.camera import NUSCENES_CAMERAS, CameraRig, CameraSpec, project, unproject


def test_nuscenes_rig():
    rig = CameraRig()
    assert rig.names == ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
    E = rig.cam_to_ego()
    for R in E[:, :3, :3]:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        assert np.isclose(np.linalg.det(R), 1.0)
    # The front camera looks along +y; the front-left one is turned to the left (-x).
    np.testing.assert_allclose(E[0, :3, 2], [0, 1, 0], atol=1e-6)
    assert E[2, 0, 2] < 0 and E[1, 0, 2] > 0


def test_point_ahead_lands_on_principal_point():
    rig = CameraRig(image_size=(160, 96))
    K, E = rig.intrinsics()[0], rig.cam_to_ego()[0]
    cam = NUSCENES_CAMERAS[0]
    px, z = project(np.array([cam.position[0], cam.position[1] + 10.0, cam.position[2]]), K, E)
    np.testing.assert_allclose(px, [79.5, 47.5], atol=1e-5)
    assert np.isclose(z, 10.0)
    # Horizontal fov: a point at the edge of the 70 deg cone maps to the image border.
    edge = np.array([cam.position[0] + 10 * np.tan(np.deg2rad(35)), cam.position[1] + 10, cam.position[2]])
    assert np.isclose(project(edge, K, E)[0][0], 79.5 + 80.0, atol=1e-4)


def test_projection_round_trip():
    rig = CameraRig(image_size=(320, 180))
    rng = np.random.default_rng(0)
    for K, E in zip(rig.intrinsics(), rig.cam_to_ego()):
        px = rng.uniform([0, 0], [320, 180], size=(100, 2))
        depth = rng.uniform(1, 50, size=100)
        pts = unproject(px, depth, K, E)
        px2, z2 = project(pts, K, E)
        np.testing.assert_allclose(px2, px, atol=1e-6)
        np.testing.assert_allclose(z2, depth, atol=1e-6)


def test_bad_rigs_are_refused():
    with pytest.raises(ValueError, match="fov_deg"):
        CameraSpec("x", 0.0, 200.0)
    with pytest.raises(ValueError, match="height"):
        CameraSpec("x", 0.0, 60.0, (0.0, 0.0, -1.0))
    with pytest.raises(ValueError, match="unique"):
        CameraRig((NUSCENES_CAMERAS[0], NUSCENES_CAMERAS[0]))
    with pytest.raises(ValueError, match="image_size"):
        CameraRig(image_size=(4, 4))
    with pytest.raises(ValueError, match="CAM_FRONT"):
        CameraRig().select(["CAM_TOP"])
