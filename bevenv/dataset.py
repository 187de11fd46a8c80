"""Rollouts to a dataset on disk, and a reader for training.

One episode is one shard: a compressed ``.npz`` of every frame's calibration, ego pose,
agent histories and futures, GT vector map and PNG-encoded camera images (optionally
depth). Shards are written atomically (temp file, then rename), so an interrupted run leaves
only whole shards and, started again, generates just the missing ones. The manifest records
the spec, package versions, seeds and split before any shard is written, and a run with a
different spec into the same folder is refused rather than mixed in. Memory stays bounded by
one episode per worker.

The manifest (rewritten atomically as each shard lands) records every shard's sha256 and
size; every reader checks them before parsing a shard, and a run started again regenerates
any shard that fails (truncated, empty, altered). A shard with no hash recorded (a
manifest from before hashes were, or a run stopped between a shard's rename and the
manifest's update) is checked by reading every member in full (ZIP's CRC-32), and the next
``generate`` into the folder records its hash.

Splits are disjoint by construction: each split draws its episode seeds from its own range,
and every generated (Town) map from the dataset's own map split (:mod:`bevenv.town.splits`):
``Town`` draws train maps, ``TownVal`` val maps, ``TownTest`` test maps, and a dataset whose
split is not its Town maps' split is refused before any work. The manifest records each
Town shard's ``map_seed`` (and the shard holds it), checked against the map the episode ran.
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from importlib.metadata import version
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from . import frames
from .atomic import write_bytes_atomic, write_json_atomic
from .env import BevEnv, idle_action
from .eval.backend import Backend, Job, Progress, Resources, as_backend
from .integrity import BadFileError, Shard, file_record, npz_bytes, read_json
from .scenarios import get_scenario
from .town.sim import TownSimEnv, episode_map_seed
from .town.splits import split_of
from .types import FUTURE_STEPS, HISTORY_STEPS
from .world import WorldState

SPLIT_SEED_OFFSET = {"train": 0, "val": 1_000_000, "test": 2_000_000}
MANIFEST = "manifest.json"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class DatasetSpec:
    scenarios: tuple[str, ...]
    episodes: int | tuple[int, ...]  # per scenario: one count for all, or one per scenario
    split: str = "train"
    seed: int = 0  # first episode seed within the split's range
    max_steps: int = 200  # per episode
    frame_stride: int = 1  # keep every n-th step as a frame
    env_options: dict = field(default_factory=dict)  # passed to BevEnv (image_size, depth, ...)

    def __post_init__(self):
        if self.split not in SPLIT_SEED_OFFSET:
            raise ValueError(f"split must be one of {list(SPLIT_SEED_OFFSET)}, got {self.split!r}")
        for name in ("max_steps", "frame_stride"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not isinstance(self.episodes, int):
            object.__setattr__(self, "episodes", tuple(self.episodes))
            if len(self.episodes) != len(self.scenarios):
                raise ValueError(f"episodes: one count for every scenario or one per scenario ({len(self.scenarios)}), "
                                 f"got {len(self.episodes)}")
        if min(self.episode_counts()) < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        for s in self.scenarios:
            get_scenario(s)
        self._check_map_splits()

    def shards(self) -> list[tuple[str, int]]:
        """(scenario, episode seed) of every shard, in a fixed order."""
        base = SPLIT_SEED_OFFSET[self.split] + self.seed
        return [(get_scenario(s).name, base + i) for s, n in zip(self.scenarios, self.episode_counts()) for i in range(n)]

    def episode_counts(self) -> tuple[int, ...]:
        """The number of episodes of each scenario."""
        return self.episodes if isinstance(self.episodes, tuple) else (self.episodes,) * len(self.scenarios)

    def map_seed(self, scenario: str, seed: int) -> int | None:
        """The generated map shard (scenario, episode seed) drives on; None for the stock layouts."""
        sc = get_scenario(scenario)
        if not issubclass(sc.simulator_class(), TownSimEnv):
            return None
        config = {**sc.config, **self.env_options.get("highway_config", {})}
        return int(episode_map_seed(config.get("map_seed"), config.get("map_split"), seed))

    def _check_map_splits(self) -> None:
        for scenario, seed in self.shards():
            map_seed = self.map_seed(scenario, seed)
            if map_seed is not None and split_of(map_seed) != self.split:
                held = {"train": "Town", "val": "TownVal", "test": "TownTest"}[self.split]
                raise ValueError(f"a {self.split} dataset may not hold {scenario}: its episode seed {seed} drives on "
                                 f"map {map_seed} of the {split_of(map_seed)} split; use {held} for generated maps "
                                 f"of the {self.split} split")


def shard_name(scenario: str, seed: int) -> str:
    return f"{scenario}-{seed:08d}.npz"


# ---------------------------------------------------------------------- one episode
def future_trajectories(states: list[WorldState], t: int, track_ids: np.ndarray, steps: int = FUTURE_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """Where each track is over the ``steps`` steps after ``t``, in the ego frame at ``t``:
    (n, steps, 2) positions and (n, steps) validity (False once the track is gone)."""
    to_ego = frames.world_to_ego_matrix(states[t].xy[0], states[t].heading[0])
    xy = np.zeros((len(track_ids), steps, 2), np.float32)
    valid = np.zeros((len(track_ids), steps), bool)
    for j, state in enumerate(states[t + 1 : t + 1 + steps]):
        rows = state.index_of(track_ids)
        ok = (rows >= 0) & (track_ids >= 0)
        xy[ok, j] = frames.apply(to_ego, state.xy[rows[ok]])
        valid[ok, j] = True
    return xy, valid


def agent_cues(states: list[WorldState], track_ids: np.ndarray) -> dict[str, np.ndarray]:
    """The intent ground truth (bevenv.signals codes) of each frame's agents: (frames, N)
    arrays in the agents' padded order, 0 / False on padding rows."""
    out = {name: np.zeros(track_ids.shape, dtype) for name, dtype in
           (("signal", np.int8), ("indicator_lit", bool), ("braking", bool), ("next_turn", np.int8))}
    for f, (state, ids) in enumerate(zip(states, track_ids)):
        rows = state.index_of(ids)
        ok = (rows >= 0) & (ids >= 0)
        for name, arr in out.items():
            arr[f, ok] = getattr(state, name)[rows[ok]]
    return out


def zone_frames(states: list[WorldState], pad_to: int) -> dict[str, np.ndarray]:
    """Each frame's work zones (bevenv.work_zones) in that frame's ego frame, padded to
    ``pad_to`` rows: ``zone_mask`` (frames, pad_to) says which rows are real."""
    n = len(states)
    out = {"zone_mask": np.zeros((n, pad_to), bool), "zone_start": np.zeros((n, pad_to, 2), np.float32),
           "zone_end": np.zeros((n, pad_to, 2), np.float32), "zone_outline": np.zeros((n, pad_to) + states[0].zone_outline.shape[1:], np.float32),
           "zone_length": np.zeros((n, pad_to), np.float32), "zone_width": np.zeros((n, pad_to), np.float32),
           "zone_lane": np.zeros((n, pad_to), np.int8), "zone_kind": np.zeros((n, pad_to), np.int8)}
    for f, state in enumerate(states):
        z = state.num_zones
        to_ego = frames.world_to_ego_matrix(state.xy[0], state.heading[0])
        out["zone_mask"][f, :z] = True
        for name in ("zone_start", "zone_end", "zone_outline"):
            out[name][f, :z] = frames.apply(to_ego, getattr(state, name).reshape(-1, 2)).reshape(getattr(state, name).shape)
        for name in ("zone_length", "zone_width", "zone_lane", "zone_kind"):
            out[name][f, :z] = getattr(state, name)
    return out


def _encode_png(images: np.ndarray) -> list[bytes]:
    return [cv2.imencode(".png", img[..., ::-1])[1].tobytes() for img in images]


def rollout_shard(spec: DatasetSpec, scenario: str, seed: int) -> dict[str, np.ndarray]:
    """Run one episode (the ego keeps lane and speed) and pack its frames."""
    env = BevEnv(scenario, **spec.env_options)
    action = idle_action(env.action_space)
    observations, states = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs, info = env.reset(seed=seed)
        map_seed = _driven_map_seed(env)
        if map_seed != spec.map_seed(scenario, seed):
            raise RuntimeError(f"{scenario} episode seed {seed} drove on map {map_seed}, "
                               f"not the manifest's {spec.map_seed(scenario, seed)}")
        for _ in range(spec.max_steps):
            observations.append(obs)
            states.append(WorldState.from_dict(info["world_state"]))
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
    env.close()
    keep = list(range(0, len(observations), spec.frame_stride))
    pngs, futures, future_valid = [], [], []
    for t in keep:
        pngs += _encode_png(observations[t]["cameras"]["images"])
        xy, valid = future_trajectories(states, t, observations[t]["agents"]["track_ids"])
        futures.append(xy)
        future_valid.append(valid)
    stack = lambda get: np.stack([get(observations[t]) for t in keep])
    out = {
        "step": np.array(keep, np.int64),
        "intrinsics": observations[0]["cameras"]["intrinsics"],
        "cam_to_ego": observations[0]["cameras"]["cam_to_ego"],
        "png": np.frombuffer(b"".join(pngs), np.uint8),
        "png_offsets": np.cumsum([0] + [len(p) for p in pngs]).astype(np.int64),
        "ego_pose": stack(lambda o: o["ego_pose"]),
        "future_xy": np.stack(futures),
        "future_valid": np.stack(future_valid),
    }
    for key in ("track_ids", "xy", "heading", "velocity", "size", "category", "valid"):
        out[f"agents_{key}"] = stack(lambda o: o["agents"][key])
    for key, value in agent_cues([states[t] for t in keep], out["agents_track_ids"]).items():
        out[f"agents_{key}"] = value
    out.update(zone_frames([states[t] for t in keep], env.config.max_work_zones))
    if map_seed is not None:
        out["map_seed"] = np.int64(map_seed)
    if "map" in observations[0]:
        for key in ("points", "classes", "instance_ids", "mask"):
            out[f"map_{key}"] = stack(lambda o: o["map"][key])
    if "depth" in observations[0]["cameras"]:
        out["depth"] = stack(lambda o: o["cameras"]["depth"]).astype(np.float16)
    return out


def _driven_map_seed(env: BevEnv) -> int | None:
    town = getattr(env.simulator, "town_map", None)
    return None if town is None else int(town.map_seed)


def write_shard(path: Path, blob: bytes) -> dict:
    """Write a shard (``npz_bytes``, made by a worker) atomically; returns its record
    (sha256 and size) for the manifest."""
    write_bytes_atomic(path, blob)
    return file_record(blob)


# ---------------------------------------------------------------------- the whole set
def _manifest(spec: DatasetSpec) -> dict:
    packages = {p: version(p) for p in ("bevenv", "highway-env", "gymnasium", "numpy", "opencv-python-headless")}
    return {
        "format": FORMAT_VERSION,
        "spec": _json_ready(asdict(spec)),
        "packages": packages,
        "history_steps": HISTORY_STEPS,
        "future_steps": FUTURE_STEPS,
        "shards": [_shard_entry(spec, s, seed) for s, seed in spec.shards()],
    }


def _json_ready(spec: dict) -> dict:
    """The spec as JSON reads it back (tuples as lists), so a resume compares like with like."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in spec.items()}


def _shard_entry(spec: DatasetSpec, scenario: str, seed: int) -> dict:
    entry = {"scenario": scenario, "seed": seed, "file": shard_name(scenario, seed)}
    map_seed = spec.map_seed(scenario, seed)
    return entry if map_seed is None else {**entry, "map_seed": map_seed}


def _identity(entry: dict) -> tuple:
    return entry["scenario"], entry["seed"], entry["file"], entry.get("map_seed")


def _check_or_write_manifest(out_dir: Path, spec: DatasetSpec) -> dict:
    manifest = _manifest(spec)
    if (out_dir / MANIFEST).exists():
        existing = read_manifest(out_dir)
        if existing["spec"] != manifest["spec"]:
            raise ValueError(f"{out_dir} holds a dataset with another spec ({existing['spec']}); use another folder")
        if [_identity(e) for e in existing["shards"]] != [_identity(e) for e in manifest["shards"]]:
            raise ValueError(f"{out_dir} holds shards on other maps (made before each Town episode drew its map "
                             f"from the dataset's split); use another folder")
        return existing
    write_json_atomic(out_dir / MANIFEST, manifest)
    return manifest


SHARD_RESOURCES = Resources(cpus=1, memory_mb=1024)


def _shard_in_worker(shard: tuple[str, int], shared) -> bytes:
    return npz_bytes(rollout_shard(shared["spec"], *shard))


def describe_shard(shard: tuple[str, int]) -> str:
    return f"{shard[0]} episode seed {shard[1]}"


def _record(entry: dict) -> dict | None:
    return {"sha256": entry["sha256"], "bytes": entry["bytes"]} if "sha256" in entry else None


def _keep_whole_shards(out_dir: Path, manifest: dict) -> list[dict]:
    """Check the shards on disk, record the hash of those that had none; returns the
    manifest entries still to (re)generate, bad shards removed."""
    todo = []
    for entry in manifest["shards"]:
        record = Shard(out_dir / entry["file"], _record(entry)).verify_or_remove()
        if record is None:
            entry.pop("sha256", None)
            entry.pop("bytes", None)
            todo.append(entry)
        else:
            entry.update(record)
    return todo


def generate(out_dir: str | Path, spec: DatasetSpec, workers: int = 1, progress: bool = True,
             backend: str | Backend = "local", ray_address: str | None = None,
             only: Sequence[str] | None = None) -> dict:
    """Write the dataset (or its missing shards) to ``out_dir``; returns the manifest.
    ``backend`` ("local" or "ray") rolls the episodes out; shards are written here only.
    ``only`` (scenarios of the spec) writes just their shards now: the manifest lists them
    all, and a later run without it adds the rest."""
    executor = as_backend(backend, workers, ray_address)  # a bad choice is refused before any work
    now = _scenarios_now(spec, only)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = _check_or_write_manifest(out_dir, spec)
    for stale in out_dir.glob("*.tmp"):  # a shard cut off mid-write
        stale.unlink()
    todo = _keep_whole_shards(out_dir, manifest)
    write_json_atomic(out_dir / MANIFEST, manifest)
    entries = {(e["scenario"], e["seed"]): e for e in todo if e["scenario"] in now}
    job = Job(_shard_in_worker, {"spec": spec}, resources=SHARD_RESOURCES, describe=describe_shard)
    wanted = [e for e in manifest["shards"] if e["scenario"] in now]
    bar = Progress(len(wanted), "generate", enabled=progress, initial=len(wanted) - len(entries))
    with executor:
        for shard, blob in bar.results(executor.run(job, list(entries))):
            entries[shard].update(write_shard(out_dir / entries[shard]["file"], blob))
            write_json_atomic(out_dir / MANIFEST, manifest)
    bar.close()
    bar.raise_failures()
    return manifest


def _scenarios_now(spec: DatasetSpec, only: Sequence[str] | None) -> set[str]:
    names = [get_scenario(s).name for s in spec.scenarios]
    if only is None:
        return set(names)
    picked = [get_scenario(s).name for s in only]
    unknown = sorted(set(picked) - set(names))
    if unknown:
        raise ValueError(f"only {unknown}: not scenarios of this dataset; accepted: {names}")
    return set(picked)


def read_manifest(root: str | Path) -> dict:
    """A dataset folder's manifest, refused (naming the folder or file) unless it is one."""
    root = Path(root)
    path = root / MANIFEST
    if not path.is_file():
        raise BadFileError(root, f"is not a bevenv dataset (no {MANIFEST})", "make one with `bevenv generate --out FOLDER`")
    manifest = read_json(path, fix="delete it and run the same `bevenv generate` again (whole shards are kept)")
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_VERSION or not isinstance(manifest.get("shards"), list):
        raise BadFileError(path, f"is not a bevenv dataset manifest (format {FORMAT_VERSION} with a list of shards)")
    return manifest


def dataset_shards(root: str | Path, manifest: dict | None = None) -> list[Shard]:
    """The dataset's shards on disk, in the manifest's order."""
    root = Path(root)
    manifest = read_manifest(root) if manifest is None else manifest
    fix = "run the same `bevenv generate` into the folder again to regenerate it"
    return [Shard(root / e["file"], _record(e), fix) for e in manifest["shards"] if (root / e["file"]).exists()]


def shard_scenario(name: str) -> str:
    """The scenario of a shard file name (:func:`shard_name`)."""
    return name.rsplit("-", 1)[0]


# ---------------------------------------------------------------------- reading
class FrameDataset:
    """Random access to frames: ``ds[i]`` is a dict of arrays with decoded images.

    Shards are loaded on demand and the most recent few kept (``cache_shards``), so a
    shuffled pass over 10,000 frames never holds more than a few episodes in memory.
    """

    def __init__(self, root: str | Path, cache_shards: int = 4, files: Sequence[str] | None = None):
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        self._shards = [s for s in dataset_shards(self.root, self.manifest)
                        if files is None or s.path.name in files]  # ``files``: only these shards
        self.files = [s.path.name for s in self._shards]
        if not self.files:
            raise ValueError(f"{self.root} has no shards yet; run `bevenv generate` first")
        counts = [len(s.read(("step",))["step"]) for s in self._shards]  # every shard verified up front
        self._index = [(k, i) for k, n in enumerate(counts) for i in range(n)]
        self._load = lru_cache(maxsize=cache_shards)(self._load_shard)

    def __len__(self) -> int:
        return len(self._index)

    def episodes(self) -> list[tuple[str, list[int]]]:
        """(shard file, its frame indices in order) for every episode."""
        out: dict[int, list[int]] = {}
        for i, (k, _) in enumerate(self._index):
            out.setdefault(k, []).append(i)
        return [(self.files[k], rows) for k, rows in out.items()]

    def step_of(self, i: int) -> int:
        """The env step of frame ``i`` (its images left undecoded)."""
        k, t = self._index[i]
        return int(self._load(k)["step"][t])

    def _load_shard(self, k: int) -> dict[str, np.ndarray]:
        return self._shards[k].read()

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        k, t = self._index[i]
        shard = self._load(k)
        num_cams = len(shard["intrinsics"])
        off = shard["png_offsets"]
        images = np.stack([
            cv2.imdecode(shard["png"][off[j] : off[j + 1]], cv2.IMREAD_COLOR)[..., ::-1]
            for j in range(t * num_cams, (t + 1) * num_cams)
        ])
        frame = {"images": images, "intrinsics": shard["intrinsics"], "cam_to_ego": shard["cam_to_ego"]}
        for name, value in shard.items():
            if name not in frame and name not in ("png", "png_offsets") and value.ndim and len(value) == len(shard["step"]):
                frame[name] = value[t]
        return frame
