"""Training and evaluation data: bevenv datasets (``bevenv generate``) held in memory.

A :class:`MapFrames` reads every shard of one or more dataset folders once and keeps only
compact bytes: the shards' PNG-encoded images as they are, the depth (when asked for) as
16-bit centimetre PNGs, and the GT map without padding. Frames decode on access (about
1 ms each), so ten thousand frames take a few hundred MB. Each frame knows its episode and
the previous frame of that episode, for temporal models.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from bevenv.dataset import dataset_shards, read_manifest, shard_scenario
from bevenv.integrity import Shard


def resize_cameras(images: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Resize (K, H, W, 3) images to ``size`` (width, height) and scale the intrinsics to match
    (pixel (0, 0) is the centre of the top-left pixel, so u' = (u + 0.5) s - 0.5)."""
    k, h, w = images.shape[:3]
    if (w, h) == tuple(size):
        return images, intrinsics
    sx, sy = size[0] / w, size[1] / h
    out = np.stack([cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA) for img in images])
    intr = intrinsics.astype(np.float64).copy()
    intr[:, 0, 0] *= sx
    intr[:, 1, 1] *= sy
    intr[:, 0, 2] = (intr[:, 0, 2] + 0.5) * sx - 0.5
    intr[:, 1, 2] = (intr[:, 1, 2] + 0.5) * sy - 0.5
    return out, intr.astype(np.float32)


def resize_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    k, h, w = depth.shape
    if (w, h) == tuple(size):
        return depth
    return np.stack([cv2.resize(d, tuple(size), interpolation=cv2.INTER_NEAREST) for d in depth])


SHARD_KEYS = ("step", "png", "png_offsets", "intrinsics", "cam_to_ego", "ego_pose", "map_points", "map_classes", "map_mask")


@dataclass
class _Shard:
    file: str
    scenario: str
    png: np.ndarray
    offsets: np.ndarray
    depth_png: list | None
    intrinsics: np.ndarray
    cam_to_ego: np.ndarray
    num_cams: int


class MapFrames:
    """Frames of one or more dataset folders. ``frames[i]`` is a dict:

    ``images`` (K, H, W, 3) uint8, ``intrinsics`` (K, 3, 3), ``cam_to_ego`` (K, 4, 4),
    ``ego_pose`` (3,), ``map_points`` (G, P, 2), ``map_classes`` (G,), optionally ``depth``
    (K, H, W) metres; plus ``episode`` and ``prev`` (index of the episode's previous frame, -1
    for its first).
    """

    def __init__(self, roots, depth: bool = False, max_episodes: int | None = None, progress: bool = False):
        roots = [roots] if isinstance(roots, (str, Path)) else list(roots)
        self.roots = [Path(r) for r in roots]
        self.with_depth = depth
        self.shards: list[_Shard] = []
        self.frame_shard, self.frame_t, self.prev, self.episode = [], [], [], []
        self.poses, self.map_points, self.map_classes, self.steps = [], [], [], []
        files = []
        for root in self.roots:
            manifest = read_manifest(root)
            if depth and not manifest["spec"]["env_options"].get("depth"):
                raise ValueError(f"{root} has no depth; generate the dataset with --depth or turn depth supervision off")
            files += dataset_shards(root, manifest)
        if not files:
            raise ValueError(f"no shards in {[str(r) for r in self.roots]}; run `bevenv generate` first")
        if max_episodes is not None:
            files = files[:max_episodes]
        from tqdm import tqdm

        for shard in tqdm(files, desc="load", unit="episode", disable=not progress):
            self._load(shard, depth)

    def _load(self, file: Shard, depth: bool) -> None:
        z = file.read(SHARD_KEYS + (("depth",) if depth else ()))
        num_cams = len(z["intrinsics"])
        depth_png = None
        if depth:
            d = np.clip(np.round(z["depth"].astype(np.float32) * 100.0), 0, 65535).astype(np.uint16)
            depth_png = [[cv2.imencode(".png", img)[1] for img in frame] for frame in d]
        shard = _Shard(str(file.path), shard_scenario(file.path.name), z["png"], z["png_offsets"], depth_png,
                       z["intrinsics"], z["cam_to_ego"], num_cams)
        k = len(self.shards)
        self.shards.append(shard)
        n = len(z["step"])
        base = len(self.frame_shard)
        mask, pts, cls = z["map_mask"], z["map_points"], z["map_classes"]
        for t in range(n):
            self.frame_shard.append(k)
            self.frame_t.append(t)
            self.prev.append(base + t - 1 if t > 0 else -1)
            self.episode.append(k)
            self.poses.append(z["ego_pose"][t].astype(np.float64))
            self.map_points.append(pts[t][mask[t]].astype(np.float32))
            self.map_classes.append(cls[t][mask[t]].astype(np.int64))
            self.steps.append(int(z["step"][t]))

    def __len__(self) -> int:
        return len(self.frame_shard)

    @property
    def num_episodes(self) -> int:
        return len(self.shards)

    def episode_frames(self, e: int) -> list[int]:
        return [i for i, k in enumerate(self.episode) if k == e]

    def images(self, i: int) -> np.ndarray:
        s = self.shards[self.frame_shard[i]]
        t, off = self.frame_t[i], s.offsets
        return np.stack([
            cv2.imdecode(s.png[off[j] : off[j + 1]], cv2.IMREAD_COLOR)[..., ::-1]
            for j in range(t * s.num_cams, (t + 1) * s.num_cams)
        ])

    def depth(self, i: int) -> np.ndarray:
        s = self.shards[self.frame_shard[i]]
        return np.stack([cv2.imdecode(b, cv2.IMREAD_UNCHANGED) for b in s.depth_png[self.frame_t[i]]]).astype(np.float32) / 100.0

    def __getitem__(self, i: int) -> dict:
        s = self.shards[self.frame_shard[i]]
        item = {
            "images": self.images(i), "intrinsics": s.intrinsics, "cam_to_ego": s.cam_to_ego,
            "ego_pose": self.poses[i], "map_points": self.map_points[i], "map_classes": self.map_classes[i],
            "episode": self.episode[i], "prev": self.prev[i], "scenario": s.scenario,
        }
        if self.with_depth:
            item["depth"] = self.depth(i)
        return item


def collate(items: list[dict], image_size: tuple[int, int]) -> dict:
    """Stack frames into tensors (images float in [-0.5, 0.5], (B, K, 3, H, W)), resizing the
    images (and scaling the intrinsics, resizing the depth) to ``image_size`` when needed."""
    from .backbone import images_to_tensor

    imgs, intr = zip(*[resize_cameras(it["images"], it["intrinsics"], image_size) for it in items])
    out = {
        "images": images_to_tensor(np.stack(imgs)),
        "intrinsics": torch.as_tensor(np.stack(intr), dtype=torch.float32),
        "cam_to_ego": torch.as_tensor(np.stack([it["cam_to_ego"] for it in items]), dtype=torch.float32),
        "ego_pose": np.stack([it["ego_pose"] for it in items]),
        "map_points": [it["map_points"] for it in items],
        "map_classes": [it["map_classes"] for it in items],
    }
    if all("depth" in it for it in items):
        out["depth"] = torch.as_tensor(np.stack([resize_depth(it["depth"], image_size) for it in items]))
    return out
