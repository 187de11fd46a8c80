"""Pinhole camera rigs: specs, intrinsics, extrinsics, projection.

Camera axes follow OpenCV: x right, y down, z forward (the optical axis). A camera's yaw
is counter-clockwise (to the left) from the ego's forward axis, its pitch positive when
tilted down. Pixel (u, v) = (0, 0) is the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

NEAR_PLANE = 0.1  # m: geometry closer than this to a camera is clipped


@dataclass(frozen=True)
class CameraSpec:
    name: str
    yaw_deg: float
    fov_deg: float  # horizontal field of view
    position: tuple[float, float, float] = (0.0, 0.0, 1.6)  # ego frame, metres
    pitch_deg: float = 0.0

    def __post_init__(self):
        if not 1.0 <= self.fov_deg <= 170.0:
            raise ValueError(f"camera {self.name!r}: fov_deg must be in [1, 170], got {self.fov_deg}")
        if self.position[2] <= 0.0:
            raise ValueError(f"camera {self.name!r}: mounting height must be above the ground, got {self.position[2]}")
        if not -60.0 <= self.pitch_deg <= 60.0:
            raise ValueError(f"camera {self.name!r}: pitch_deg must be in [-60, 60], got {self.pitch_deg}")

    def rotation(self) -> np.ndarray:
        """(3, 3) camera-to-ego rotation; its columns are the camera axes in the ego frame."""
        yaw, pitch = np.deg2rad(self.yaw_deg), np.deg2rad(self.pitch_deg)
        forward_flat = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        right = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        forward = np.cos(pitch) * forward_flat + np.sin(pitch) * down
        down_tilted = np.cos(pitch) * down - np.sin(pitch) * forward_flat
        return np.stack([right, down_tilted, forward], axis=1)


# The six nuScenes cameras: their mounting yaws and fields of view (70 deg, the back camera
# 110 deg), mounted at 1.6 m on highway-env's 5 m car, whose centre is the ego origin.
NUSCENES_CAMERAS: tuple[CameraSpec, ...] = (
    CameraSpec("CAM_FRONT", 0.0, 70.0, (0.0, 1.0, 1.6)),
    CameraSpec("CAM_FRONT_RIGHT", -55.0, 70.0, (0.5, 0.9, 1.6)),
    CameraSpec("CAM_FRONT_LEFT", 55.0, 70.0, (-0.5, 0.9, 1.6)),
    CameraSpec("CAM_BACK", 180.0, 110.0, (0.0, -1.4, 1.6)),
    CameraSpec("CAM_BACK_LEFT", 110.0, 70.0, (-0.5, -0.3, 1.6)),
    CameraSpec("CAM_BACK_RIGHT", -110.0, 70.0, (0.5, -0.3, 1.6)),
)
DEFAULT_IMAGE_SIZE = (160, 96)  # width, height: small enough to train on a CPU
NUSCENES_LIKE_IMAGE_SIZE = (800, 450)  # half of nuScenes' 1600 x 900


@dataclass(frozen=True)
class CameraRig:
    """A set of cameras sharing one image size."""

    cameras: tuple[CameraSpec, ...] = NUSCENES_CAMERAS
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE  # width, height

    def __post_init__(self):
        if not self.cameras:
            raise ValueError("a camera rig needs at least one camera")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        w, h = self.image_size
        if not (isinstance(w, (int, np.integer)) and isinstance(h, (int, np.integer)) and 8 <= w <= 4096 and 8 <= h <= 4096):
            raise ValueError(f"image_size must be two integers (width, height) in [8, 4096], got {self.image_size}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    @property
    def width(self) -> int:
        return int(self.image_size[0])

    @property
    def height(self) -> int:
        return int(self.image_size[1])

    def with_size(self, image_size: tuple[int, int]) -> "CameraRig":
        return replace(self, image_size=(int(image_size[0]), int(image_size[1])))

    def select(self, names: list[str] | tuple[str, ...]) -> "CameraRig":
        """A rig with only the named cameras, in the order given."""
        by_name = {c.name: c for c in self.cameras}
        unknown = [n for n in names if n not in by_name]
        if unknown:
            raise ValueError(f"unknown camera(s) {unknown}; accepted: {list(by_name)}")
        return replace(self, cameras=tuple(by_name[n] for n in names))

    def intrinsics(self) -> np.ndarray:
        """(K, 3, 3) pinhole matrices: square pixels, principal point at the image centre."""
        w, h = self.image_size
        out = np.zeros((len(self.cameras), 3, 3), np.float32)
        for k, cam in enumerate(self.cameras):
            f = (w / 2.0) / np.tan(np.deg2rad(cam.fov_deg) / 2.0)
            out[k] = [[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]]
        return out

    def cam_to_ego(self) -> np.ndarray:
        """(K, 4, 4) rigid transforms from camera to ego coordinates."""
        out = np.tile(np.eye(4, dtype=np.float32), (len(self.cameras), 1, 1))
        for k, cam in enumerate(self.cameras):
            out[k, :3, :3] = cam.rotation()
            out[k, :3, 3] = cam.position
        return out


def project(points_ego: np.ndarray, intrinsics: np.ndarray, cam_to_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project ego-frame points (..., 3) into one camera: (pixels (..., 2), depth (...)).

    Depth is the z coordinate in the camera frame; pixels are only meaningful where
    depth > NEAR_PLANE.
    """
    ego_to_cam = np.linalg.inv(cam_to_ego.astype(np.float64))
    cam = points_ego @ ego_to_cam[:3, :3].T + ego_to_cam[:3, 3]
    z = cam[..., 2]
    uvw = cam @ intrinsics.astype(np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = uvw[..., :2] / uvw[..., 2:3]
    return pixels, z


def unproject(pixels: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, cam_to_ego: np.ndarray) -> np.ndarray:
    """Inverse of :func:`project`: pixels (..., 2) at z-depth (...) to ego points (..., 3)."""
    rays = np.concatenate([pixels, np.ones(pixels.shape[:-1] + (1,))], axis=-1) @ np.linalg.inv(intrinsics.astype(np.float64)).T
    cam = rays * np.asarray(depth)[..., None]
    return cam @ cam_to_ego[:3, :3].astype(np.float64).T + cam_to_ego[:3, 3]
