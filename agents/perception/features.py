"""Save a map model's outputs over a generated dataset, for training predictors on them.

As in the paper (and Gu et al., CVPR 2024), the map model is trained first; then it runs
over every episode of a prediction dataset and its outputs are stored: the BEV grid
(float16) and the decoded vector map with scores and per-vertex Laplace scales. Those three
things feed every predictor setup (``baseline``, ``unc``, ``bev``) without running the
map model again.

The model runs exactly as it does in the environment loop (:class:`.runtime.MapPerception`):
memory reset at the episode's start, and temporal configs encode *every* frame in order up
to the last sampled one so their memory is what it would be at 10 Hz (the 3 s after it
feed no sample); single-frame configs encode only the sampled frames. One output shard per dataset shard, written atomically, so an interrupted run
resumes with the shards still missing. A manifest records the checkpoint and options, and a
run with different ones into the same folder is refused. As for datasets
(:mod:`bevenv.dataset`), the manifest records every shard's sha256 and size, readers check
them, and a resumed run writes again any shard that fails.

Sampled frames are the ones a predictor can be trained and scored on: a full 2 s history
behind them and the full 3 s future ahead (``sample_steps``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from bevenv.atomic import write_json_atomic
from bevenv.dataset import MANIFEST, FrameDataset, write_shard
from bevenv.eval.backend import Backend, Job, Progress, Resources, as_backend, local_file
from bevenv.eval.provenance import file_sha256
from bevenv.integrity import BadFileError, Shard, npz_bytes, read_json
from bevenv.types import FUTURE_STEPS, HISTORY_STEPS, CameraFrame

from .runtime import MapPerception

FEATURES_FORMAT = "bevenv-map-features/1"


@dataclass(frozen=True)
class FeatureSpec:
    checkpoint: str
    sample_stride: int = 2  # keep every n-th eligible frame
    score_threshold: float = 0.3  # decoded elements kept (MapTR's scores are sigmoid/softmax)
    max_elements: int = 40  # decoded elements stored per frame, best first

    def __post_init__(self):
        if self.sample_stride < 1:
            raise ValueError(f"sample_stride must be >= 1, got {self.sample_stride}")
        if not 0.0 <= self.score_threshold < 1.0:
            raise ValueError(f"score_threshold must be in [0, 1), got {self.score_threshold}")


def sample_steps(steps: np.ndarray, stride: int) -> np.ndarray:
    """Indices of the frames with a full history behind and a full future ahead.

    ``steps`` are the env steps of a shard's frames (consecutive when generated with
    stride 1). A frame at step s qualifies when s >= HISTORY_STEPS - 1 and the episode
    reaches s + FUTURE_STEPS; every ``stride``-th qualifying frame is kept.
    """
    steps = np.asarray(steps)
    if len(steps) > 1 and np.any(np.diff(steps) != 1):
        raise ValueError("prediction datasets need every step (generate with --stride 1)")
    last = steps[-1] if len(steps) else -1
    ok = np.flatnonzero((steps >= HISTORY_STEPS - 1) & (steps + FUTURE_STEPS <= last))
    return ok[:: stride]


def _pad_maps(maps, max_elements: int, num_points: int) -> dict[str, np.ndarray]:
    s = len(maps)
    out = {
        "map_points": np.zeros((s, max_elements, num_points, 2), np.float32),
        "map_scale": np.zeros((s, max_elements, num_points, 2), np.float16),
        "map_classes": np.zeros((s, max_elements), np.int64),
        "map_scores": np.zeros((s, max_elements), np.float32),
        "map_mask": np.zeros((s, max_elements), bool),
    }
    for i, vmap in enumerate(maps):
        m = min(vmap.num_elements, max_elements)
        out["map_points"][i, :m] = vmap.points[:m]
        out["map_scale"][i, :m] = vmap.laplace_scale[:m]
        out["map_classes"][i, :m] = vmap.classes[:m]
        out["map_scores"][i, :m] = vmap.scores[:m]
        out["map_mask"][i, :m] = True
    return out


def episode_features(perception: MapPerception, frames: FrameDataset, indices: list[int],
                     spec: FeatureSpec) -> dict[str, np.ndarray]:
    """Run the map model over one episode's frames (dataset indices, in order). Frames are
    decoded one at a time, as the model reaches them: the episode's images are never held."""
    steps = np.array([frames.step_of(i) for i in indices])
    keep = sample_steps(steps, spec.sample_stride)
    wanted = set(keep.tolist())
    perception.reset()
    bevs, maps = [], []
    run_every_frame = perception.cfg.temporal_model
    num_points = None
    last = int(keep[-1]) if len(keep) else -1
    for j, i in enumerate(indices[: last + 1]):  # the frames after the last sample feed no memory
        if not run_every_frame and j not in wanted:
            continue
        frame = frames[i]
        num_points = frame["map_points"].shape[1]
        cams = CameraFrame(images=frame["images"], intrinsics=frame["intrinsics"], cam_to_ego=frame["cam_to_ego"],
                           names=tuple(str(k) for k in range(len(frame["intrinsics"]))))
        bev = perception.encode(cams, frame["ego_pose"])
        if j in wanted:
            bevs.append(bev.astype(np.float16))
            maps.append(perception.decode(bev))
    if num_points is None:  # no frame run: an episode too short to sample
        num_points = frames[indices[0]]["map_points"].shape[1]
    out = {"frame": keep.astype(np.int64), "step": steps[keep].astype(np.int64),
           "bev": np.stack(bevs) if bevs else np.zeros((0, perception.cfg.channels, perception.cfg.bev_h,
                                                       perception.cfg.bev_w), np.float16)}
    out.update(_pad_maps(maps, spec.max_elements, num_points))
    return out


REWRITE = "run the same `bevenv cache-features` again to write it again"


def read_feature_manifest(folder: str | Path) -> dict:
    """A feature folder's manifest, refused (naming the folder or file) unless it is one."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.is_file():
        raise BadFileError(folder, f"is not a `bevenv cache-features` folder (no {MANIFEST})")
    manifest = read_json(path, fix="delete it and run the same `bevenv cache-features` again (whole shards are kept)")
    if not isinstance(manifest, dict) or manifest.get("format") != FEATURES_FORMAT:
        raise BadFileError(path, f"is not a map-feature manifest (format {FEATURES_FORMAT})")
    return manifest


def feature_shard(folder: str | Path, manifest: dict, name: str) -> Shard:
    """The features of dataset shard ``name``, with the record the manifest holds of it."""
    return Shard(Path(folder) / name, manifest.get("shards", {}).get(name), REWRITE)


def _check_or_write_manifest(out_dir: Path, identity: dict) -> dict:
    """The folder's manifest: ``identity`` (what made the features) and ``shards``, the
    record of every shard written."""
    if (out_dir / MANIFEST).exists():
        old = read_feature_manifest(out_dir)
        made_with = {k: v for k, v in old.items() if k != "shards"}
        if made_with != identity:
            raise ValueError(f"{out_dir} holds features made with {made_with}, not {identity}; use another --out")
        return {**identity, "shards": old.get("shards", {})}
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = {**identity, "shards": {}}
    write_json_atomic(out_dir / MANIFEST, manifest)
    return manifest


FEATURE_RESOURCES = Resources(cpus=1, memory_mb=2048)
_PERCEPTIONS: dict[tuple, MapPerception] = {}  # per worker process


def _perception(spec: FeatureSpec, threads: int, runtime: str = "torch") -> MapPerception:
    """The map model, loaded once per process (on a Ray worker: from its shipped checkpoint)."""
    path = local_file(spec.checkpoint)
    key = (path, file_sha256(path), spec.score_threshold, spec.max_elements, threads, runtime)
    if key not in _PERCEPTIONS:
        _PERCEPTIONS.clear()
        _PERCEPTIONS[key] = MapPerception(path, score_threshold=spec.score_threshold, threads=threads,
                                          max_elements=spec.max_elements, runtime=runtime)
    return _PERCEPTIONS[key]


def _shard_in_worker(name: str, shared) -> bytes:
    frames = FrameDataset(shared["data"], cache_shards=1, files=[name])
    (_, rows), = frames.episodes()
    perception = _perception(shared["spec"], shared["threads"], shared.get("runtime", "torch"))
    return npz_bytes(episode_features(perception, frames, rows, shared["spec"]))


def cache_features(data_root: str | Path, out_dir: str | Path, spec: FeatureSpec, threads: int = 1,
                   progress: bool = True, workers: int = 1, backend: str | Backend = "local",
                   ray_address: str | None = None, runtime: str = "torch") -> Path:
    """Write ``out_dir/<shard>.npz`` for every shard of ``data_root``; skip the ones done.
    One task per shard on ``backend`` (each worker reads the dataset at ``data_root``, so on
    a cluster that path must be on a shared filesystem); shards are written here only."""
    executor = as_backend(backend, workers, ray_address)  # a bad choice is refused before any work
    frames = FrameDataset(data_root, cache_shards=1)
    perception = _perception(spec, threads, runtime)
    out_dir = Path(out_dir)
    ckpt = perception.checkpoint
    manifest = _check_or_write_manifest(out_dir, {
        "format": FEATURES_FORMAT, "config": perception.cfg.name, "checkpoint_step": int(ckpt.get("step", 0)),
        "data": str(Path(data_root)), **asdict(spec),
    })
    shards = manifest["shards"]
    for stale in out_dir.glob("*.tmp"):  # a shard cut off mid-write
        stale.unlink()
    todo = []
    for name, _ in frames.episodes():
        record = feature_shard(out_dir, manifest, name).verify_or_remove()
        if record is None:
            shards.pop(name, None)
            todo.append(name)
        else:
            shards[name] = record
    write_json_atomic(out_dir / MANIFEST, manifest)
    job = Job(_shard_in_worker, {"spec": spec, "data": str(Path(data_root).resolve()), "threads": threads, "runtime": runtime},
              (spec.checkpoint,), replace(FEATURE_RESOURCES, cpus=threads), describe=lambda name: f"shard {name}")
    bar = Progress(len(todo), f"features {perception.name}", enabled=progress)
    with executor:
        for name, blob in bar.results(executor.run(job, todo)):
            shards[name] = write_shard(out_dir / name, blob)
            write_json_atomic(out_dir / MANIFEST, manifest)
    bar.close()
    bar.raise_failures()
    return out_dir
