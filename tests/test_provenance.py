"""Results that cannot go stale: producer fingerprints, one writer per folder, atomic files,
and one-line CLI errors for every expected failure."""

from __future__ import annotations

import json
import shutil
import sys
import textwrap
from pathlib import Path

import pytest

from bevenv import atomic, cli
from bevenv import predictor as predictor_module
from bevenv.eval import output, provenance, runner
from test_entry_point import PLUGIN  # a stand-still predictor, written to a file the tests can edit

ROOT = Path(__file__).resolve().parents[1]



@pytest.fixture
def still(tmp_path, monkeypatch):
    """A predictor whose source lives in a file the test can edit, registered as 'still'."""
    folder = tmp_path / "plug"
    folder.mkdir()
    (folder / "still_predictor.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(folder))
    monkeypatch.delitem(sys.modules, "still_predictor", raising=False)
    import still_predictor

    predictor_module.available_predictors()  # the built-ins first, so the copy holds them
    monkeypatch.setattr(predictor_module, "_REGISTRY", dict(predictor_module._REGISTRY))
    predictor_module.register_predictor("still", still_predictor.StandStill)
    return folder / "still_predictor.py"


def small(out, predictors=("still",), **kwargs):
    return runner.evaluate(["Roundabout"], list(predictors), episodes=1, steps=4, out=out, progress=False, **kwargs)


def test_every_record_names_its_producer(tmp_path, still):
    records = small(tmp_path).records
    fp = records[0]["producer"]
    assert fp["bevenv"] == provenance.package_version()
    assert fp["predictor"]["spec"] == "still" and fp["predictor"]["class"] == "still_predictor.StandStill"
    assert len(fp["predictor"]["source_sha256"]) == 64
    assert all(r["env_kwargs"]["ego"] == "autopilot" for r in records)  # the API's default is the CLI's


def test_an_edited_predictor_is_refused_then_replaced_with_overwrite(tmp_path, still):
    first = small(tmp_path).records
    still.write_text(PLUGIN + "\n# edited\n")
    with pytest.raises(ValueError, match=r"'still' \(predictor.source_sha256: \w{12} -> \w{12}\).*--overwrite"):
        small(tmp_path)
    again = small(tmp_path, overwrite=True).records
    assert again[0]["producer"] != first[0]["producer"]
    on_disk = runner.read_records(tmp_path / "results.jsonl")[0]
    assert len(on_disk) == 2 and all(r["producer"] == again[0]["producer"] for r in on_disk)


def test_another_perception_checkpoint_under_the_same_name_is_refused(tmp_path, still):
    ckpt = tmp_path / "mapmodel.pt"
    shutil.copy(ROOT / "checkpoints" / "maptr.pt", ckpt)
    small(tmp_path / "out", ["constant_velocity"], perception=str(ckpt))
    shutil.copy(ROOT / "checkpoints" / "streammapnet.pt", ckpt)
    with pytest.raises(ValueError, match=r"constant_velocity@mapmodel.*perception.checkpoint_sha256"):
        small(tmp_path / "out", ["constant_velocity"], perception=str(ckpt))


def test_records_without_a_fingerprint_are_refused(tmp_path, still):
    small(tmp_path)
    path = tmp_path / "results.jsonl"
    old = [{k: v for k, v in r.items() if k != "producer"} for r in runner.read_records(path)[0]]
    path.write_text("".join(json.dumps(r) + "\n" for r in old))
    with pytest.raises(ValueError, match="no fingerprint"):
        small(tmp_path)


def test_a_second_writer_is_refused(tmp_path, still):
    with output.OutputLock(tmp_path):
        with pytest.raises(ValueError, match="being written by another run"):
            small(tmp_path)
    small(tmp_path)  # released


def test_lines_that_are_not_records_are_named(tmp_path, still):
    (tmp_path / "results.jsonl").write_text("{}\n")
    with pytest.raises(ValueError, match=r"results.jsonl:1 is not a bevenv results record"):
        small(tmp_path)
    (tmp_path / "results.jsonl").write_text(json.dumps({"kind": "closed_loop", "scenario": "Roundabout"}) + "\n")
    with pytest.raises(ValueError, match="holds closed-loop records"):
        small(tmp_path)


def test_atomic_write_keeps_the_old_file_when_the_write_fails(tmp_path, monkeypatch):
    path = atomic.write_json_atomic(tmp_path / "summary.json", {"rows": [1]})

    def disk_full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "fsync", disk_full)
    with pytest.raises(OSError):
        atomic.write_json_atomic(path, {"rows": [2]})
    assert json.loads(path.read_text()) == {"rows": [1]}
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]  # no temporary left behind


# ---------------------------------------------------------------------- the command line
def one_line_error(capsys, argv) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("bevenv: error: ") and "\n" not in err and "Traceback" not in err
    return err


EVAL = ["eval", "--scenarios", "Roundabout", "--episodes", "1", "--steps", "4", "--quiet"]


def test_cli_errors_are_one_line_and_name_the_file(tmp_path, capsys):
    out = str(tmp_path / "out")
    err = one_line_error(capsys, [*EVAL, "--predictors", "constant_velocity", "--perception", "missing.pt", "--out", out])
    assert "missing.pt" in err and not Path(out).exists()  # checked before any work
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert str(blocker) in one_line_error(capsys, [*EVAL, "--predictors", "constant_velocity", "--out", str(blocker / "sub")])
    err = one_line_error(capsys, [*EVAL, "--predictors", "lane_following", "--perception", str(ROOT / "checkpoints/maptr.pt"),
                                  "--out", out])
    assert "centerline" in err and "maptr" in err


@pytest.mark.parametrize("command", [[*EVAL, "--predictors", "constant_velocity"], ["generate", "--out", "x"], ["train-map", "--config", "maptr", "--data", "d", "--out", "o"],
                                     ["train-predictor", "--setup", "bev", "--data", "d", "--out", "o"], ["video"]])
def test_negative_seeds_are_refused_by_every_command(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main([*command, "--seed", "-1"])
    assert exit_.value.code == 2 and "a seed must be a non-negative integer" in capsys.readouterr().err


def test_debug_shows_the_traceback(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        cli.main([*EVAL, "--predictors", "constant_velocity", "--perception", "missing.pt", "--out", str(tmp_path), "--debug"])


def test_the_api_refuses_a_negative_seed(tmp_path, still):
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        small(tmp_path, seed=-1)


def test_a_broken_entry_point_is_skipped_with_a_warning(tmp_path, monkeypatch, capsys):
    dist = tmp_path / "brokenplug-0.3.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: brokenplug\nVersion: 0.3\n")
    (dist / "entry_points.txt").write_text(textwrap.dedent("""\
        [bevenv.predictors]
        broken = myplug.nonexistent:Foo
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(predictor_module, "_REGISTRY", dict(predictor_module._REGISTRY))
    monkeypatch.setattr(predictor_module, "_entry_points_loaded", False)
    with pytest.warns(UserWarning, match=r"'broken' = 'myplug.nonexistent:Foo' of brokenplug 0.3"):
        names = predictor_module.available_predictors()
    assert "constant_velocity" in names and "broken" not in names
