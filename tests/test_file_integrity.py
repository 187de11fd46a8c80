"""Corrupt datasets, feature caches and checkpoints: refused with the file's name, or regenerated."""

import json
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from bevenv.agents.perception.checkpoint import (HASH_KEY, add_content_hash, checkpoint_hash, content_hash,
                                                 load_checkpoint, read_checkpoint, save_atomic)
from bevenv.agents.perception.data import MapFrames
from bevenv.agents.perception.model import MapModel
from bevenv.agents.predictors.hivt.data import load_samples
from bevenv.cli import main
from bevenv.dataset import DatasetSpec, FrameDataset, generate, shard_name
from bevenv.integrity import BadFileError, sha256_bytes

from perception_tiny import TINY, one_thread, tiny  # noqa: F401  (one_thread: autouse fixture)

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


COMMITTED = Path(__file__).resolve().parents[1] / "checkpoints"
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


# ---------------------------------------------------------------------- checkpoints
@pytest.fixture
def checkpoint(tmp_path):
    torch.manual_seed(0)
    cfg = tiny("maptrv2")
    path = tmp_path / "tiny.pt"
    save_atomic({"format": "bevenv-map-model/1", "config": cfg.to_dict(), "model": MapModel(cfg).state_dict(), "step": 3}, path)
    return path


def flip_tensor_data(path):
    """Flip one byte in the middle of the largest tensor's stored bytes."""
    tensor = max(load_checkpoint(path)["model"].values(), key=lambda t: t.numel())
    raw = tensor.numpy().tobytes()
    at = path.read_bytes().find(raw)
    assert at > 0
    flip_at(path, at + len(raw) // 2)


@pytest.mark.parametrize("corrupt", [truncate, empty, flip_header, flip_tensor_data])
def test_a_damaged_checkpoint_is_refused_naming_it(checkpoint, corrupt):
    corrupt(checkpoint)
    with pytest.raises(BadFileError, match=re.escape(str(checkpoint))):
        load_checkpoint(checkpoint)


def test_files_that_are_not_checkpoints_are_named(tmp_path):
    script = tmp_path / "some_file.py"
    script.write_text("print('hello')\n")
    torch.save([1, 2, 3], tmp_path / "list.pt")
    for path, problem in ((script, "not a PyTorch checkpoint"), (tmp_path / "missing.pt", "does not exist"),
                          (tmp_path, "is not a file"), (tmp_path / "list.pt", "not a bevenv map-model checkpoint")):
        with pytest.raises(BadFileError, match=re.escape(str(path)) + ".*" + problem):
            load_checkpoint(path)


def test_the_content_hash_covers_every_tensor_and_value(checkpoint):
    ckpt = load_checkpoint(checkpoint)
    assert checkpoint_hash(checkpoint) == ckpt[HASH_KEY] == content_hash(ckpt)
    name = next(iter(ckpt["model"]))
    one_ulp = {**ckpt, "model": {**ckpt["model"], name: torch.nextafter(ckpt["model"][name], torch.tensor(1.0))}}
    as_half = {**ckpt, "model": {k: v.half() for k, v in ckpt["model"].items()}}
    assert content_hash({**ckpt, "model": dict(reversed(ckpt["model"].items()))}) == ckpt[HASH_KEY]  # canonical order
    for changed in (one_ulp, as_half, {**ckpt, "step": 4}):
        assert content_hash(changed) != ckpt[HASH_KEY]


def test_an_old_checkpoint_warns_and_add_content_hash_changes_no_weight(tmp_path):
    cfg = tiny("maptr")
    old = {"format": "bevenv-map-model/1", "config": cfg.to_dict(), "model": MapModel(cfg).half().state_dict(),
           "command": "bevenv train-map ...", "metrics": {"mAP": 0.5}}
    path = tmp_path / "old.pt"
    torch.save(old, path)
    with pytest.warns(UserWarning, match="no content hash"):
        load_checkpoint(path)
    digest = add_content_hash(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        new = load_checkpoint(path)
    assert new.pop(HASH_KEY) == digest == content_hash(old)
    assert new.keys() == old.keys() and {k: v for k, v in new.items() if k != "model"} == {k: v for k, v in old.items() if k != "model"}
    assert all(new["model"][k].dtype == v.dtype and torch.equal(new["model"][k], v) for k, v in old["model"].items())
    assert add_content_hash(path) == digest  # once is enough


@pytest.mark.parametrize("name", ["maptr", "maptrv2", "maptrv2-cl", "streammapnet", "hivt-unc-streammapnet"])
def test_the_committed_checkpoints_carry_their_hash(name):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ckpt = read_checkpoint(COMMITTED / f"{name}.pt")
    assert ckpt[HASH_KEY] == content_hash(ckpt)
    assert f"| {name}.pt | {ckpt[HASH_KEY]} |" in (COMMITTED / "README.md").read_text()


# ---------------------------------------------------------------------- the CLI: one line naming the file
@pytest.mark.parametrize("command", ["eval-map", "train-map", "cache-features"])
def test_the_map_commands_name_a_bad_shard_in_one_line(checkpoint, dataset, tmp_path, capsys, command):
    args = {"eval-map": ["--checkpoint", str(checkpoint)], "cache-features": ["--checkpoint", str(checkpoint)],
            "train-map": ["--config", "maptr", "--out", str(tmp_path / "run"),
                          *(f"--set={k}={json.dumps(v)}" for k, v in TINY.items())]}[command]
    empty(shard(dataset, 1))
    assert main([command, *args, "--data", str(dataset), "--quiet"]) == 2
    assert capsys.readouterr().err.splitlines() == [f"bevenv: error: {shard(dataset, 1)}: is empty (0 bytes); run the "
                                                    "same `bevenv generate` into the folder again to regenerate it"]


def test_eval_map_names_a_corrupt_checkpoint_in_one_line(checkpoint, dataset, capsys):
    flip_tensor_data(checkpoint)
    assert main(["eval-map", "--checkpoint", str(checkpoint), "--data", str(dataset), "--quiet"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"bevenv: error: {checkpoint}: its content no longer matches")
