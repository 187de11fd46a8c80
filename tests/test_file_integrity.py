"""Corrupt datasets, feature caches and checkpoints: refused with the file's name, or regenerated."""

import json
import re
import shutil

import numpy as np
import pytest

from bevenv.agents.perception.data import MapFrames
from bevenv.agents.predictors.hivt.data import load_samples
from bevenv.dataset import DatasetSpec, FrameDataset, generate, shard_name
from bevenv.integrity import BadFileError, sha256_bytes

SPEC = DatasetSpec(("Intersection",), episodes=2, max_steps=6, env_options={"image_size": [64, 32], "ego": "autopilot"})


def truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def empty(path):
    path.write_bytes(b"")


def flip_at(path, offset):
    blob = bytearray(path.read_bytes())
    blob[offset] ^= 0xFF
    path.write_bytes(bytes(blob))


def flip_middle(path):
    flip_at(path, path.stat().st_size // 2)


def flip_header(path):
    flip_at(path, 0)


CORRUPTIONS = [truncate, empty, flip_middle, flip_header]


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    root = tmp_path_factory.mktemp("clean")
    generate(root, SPEC, progress=False)
    return root


@pytest.fixture
def dataset(clean, tmp_path):
    """A fresh copy of the clean dataset, to damage."""
    return shutil.copytree(clean, tmp_path / "ds")


def shard(root, k=0):
    return root / shard_name(*SPEC.shards()[k])


def arrays(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def strip_hashes(root):
    manifest = json.loads((root / "manifest.json").read_text())
    for entry in manifest["shards"]:
        del entry["sha256"], entry["bytes"]
    (root / "manifest.json").write_text(json.dumps(manifest))


# ---------------------------------------------------------------------- datasets
def test_the_manifest_records_every_shards_hash(clean):
    manifest = json.loads((clean / "manifest.json").read_text())
    for entry in manifest["shards"]:
        blob = (clean / entry["file"]).read_bytes()
        assert entry["sha256"] == sha256_bytes(blob) and entry["bytes"] == len(blob)


@pytest.mark.parametrize("corrupt", [truncate, empty, flip_middle])
def test_generate_again_regenerates_a_bad_shard(dataset, clean, corrupt):
    bad, good = shard(dataset, 0), shard(dataset, 1)
    corrupt(bad)
    untouched = good.stat().st_mtime_ns
    with pytest.warns(UserWarning, match=re.escape(str(bad))):
        generate(dataset, SPEC, progress=False)
    fresh, original = arrays(bad), arrays(shard(clean, 0))
    assert fresh.keys() == original.keys() and all(np.array_equal(fresh[k], original[k]) for k in fresh)
    assert good.stat().st_mtime_ns == untouched  # a whole shard is left alone
    entry = json.loads((dataset / "manifest.json").read_text())["shards"][0]
    assert entry["sha256"] == sha256_bytes(bad.read_bytes())
    FrameDataset(dataset)  # reads clean now


READERS = {
    "FrameDataset": lambda root: [frame for ds in [FrameDataset(root)] for frame in (ds[i] for i in range(len(ds)))],
    "MapFrames": MapFrames,
    "load_samples": load_samples,
}


@pytest.mark.parametrize("corrupt", CORRUPTIONS)
@pytest.mark.parametrize("reader", READERS)
def test_readers_refuse_a_bad_shard_and_name_it(dataset, reader, corrupt):
    corrupt(shard(dataset, 1))
    with pytest.raises(BadFileError, match=re.escape(str(shard(dataset, 1)))):
        READERS[reader](dataset)


def test_a_manifest_without_hashes_is_checked_by_crc_and_gets_them_on_generate(dataset, clean):
    strip_hashes(dataset)
    assert len(READERS["FrameDataset"](dataset)) == 12  # whole shards still read
    flip_middle(shard(dataset, 1))
    with pytest.raises(BadFileError, match=re.escape(str(shard(dataset, 1)))):
        READERS["FrameDataset"](dataset)
    with pytest.warns(UserWarning, match=re.escape(str(shard(dataset, 1)))):
        generate(dataset, SPEC, progress=False)
    manifest = json.loads((dataset / "manifest.json").read_text())
    assert [e["sha256"] for e in manifest["shards"]] == [sha256_bytes(shard(dataset, k).read_bytes()) for k in (0, 1)]
    assert shard(dataset, 0).read_bytes() == shard(clean, 0).read_bytes()  # kept: it was whole


@pytest.mark.parametrize("reader", [*READERS, "generate"])
def test_a_truncated_manifest_is_named(dataset, reader):
    truncate(dataset / "manifest.json")
    read = (lambda root: generate(root, SPEC, progress=False)) if reader == "generate" else READERS[reader]
    with pytest.raises(BadFileError, match=re.escape(str(dataset / "manifest.json")) + ".*JSON"):
        read(dataset)


@pytest.mark.parametrize("reader", READERS)
def test_a_folder_that_is_not_a_dataset_is_named(tmp_path, reader):
    (tmp_path / "notes.txt").write_text("hello")
    for folder in (tmp_path, tmp_path / "missing"):
        with pytest.raises(BadFileError, match=re.escape(str(folder)) + ": is not a bevenv dataset"):
            READERS[reader](folder)
