"""Execution backends: local and Ray give the same results; failures, retries, shipping.

The Ray tests share one local Ray of 2 CPUs (started once for this module) and are
skipped, saying why, where Ray is not installed (``pip install -e '.[ray]'``).
"""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

import torch

import backend_tasks
from backend_tasks import always_die, die_once, square, where_am_i
from bevenv import cli
from bevenv.agents.perception.checkpoint import FORMAT as MAP_FORMAT
from bevenv.agents.perception.checkpoint import save_atomic
from bevenv.agents.perception.features import FeatureSpec, cache_features
from bevenv.agents.perception.model import MapModel
from bevenv.agents.predictors.kinematic import ConstantVelocityPredictor as ConstantVelocity
from bevenv.dataset import DatasetSpec, generate
from bevenv.eval import backend as backend_module
from bevenv.eval.backend import Job, LocalBackend, Progress, Resources, TaskFailure, TasksFailed, local_file, make_backend
from bevenv.eval.closed_loop import evaluate_closed_loop
from bevenv.eval.prediction_table import TablePlan, build
from bevenv.eval.runner import evaluate
from perception_tiny import one_thread, tiny  # noqa: F401  (one_thread: autouse fixture)

needs_ray = pytest.mark.skipif(not backend_module.ray_available(), reason="Ray is not installed (pip install 'bevenv[ray]')")


def collect(backend, job, tasks):
    progress = Progress(len(tasks), "test", enabled=False)
    done = sorted(progress.results(backend.run(job, tasks)))
    progress.close()
    return done, progress.failures


# ---------------------------------------------------------------------- local
def test_local_failure_is_reported_and_the_run_goes_on():
    job = Job(square, {"offset": 1, "bad": 3}, describe=lambda t: f"task {t}")
    done, failures = collect(LocalBackend(2), job, [1, 2, 3, 4])  # in a pool (in-process: the Ray test compares)
    assert done == [(1, 2), (2, 5), (4, 17)]
    assert len(failures) == 1 and str(failures[0]).startswith("task 3: ValueError: no square for 3")
    with pytest.raises(TasksFailed, match="(?s)1 task.*task 3: ValueError"):
        _raise(failures)


def _raise(failures):
    progress = Progress(0, "x", enabled=False)
    progress.failures.extend(failures)
    progress.raise_failures()


def test_bad_backend_options_say_what_is_accepted():
    with pytest.raises(ValueError, match="unknown backend 'spark'; choose one of local, ray"):
        make_backend("spark")
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        make_backend("local", workers=0)
    with pytest.raises(ValueError, match="--ray-address needs --backend ray"):
        make_backend("local", address="auto")


def test_ray_missing_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    with pytest.raises(ValueError, match=r"--backend ray needs Ray: pip install 'bevenv\[ray\]'"):
        make_backend("ray")


def test_command_line_refuses_a_ray_address_without_ray(tmp_path, capsys):
    argv = ["eval", "--scenarios", "Roundabout", "--predictors", "constant_velocity", "--episodes", "1", "--steps", "3",
            "--out", str(tmp_path), "--ray-address", "auto", "--quiet", "--no-figures"]
    assert cli.main(argv) == 2
    assert "--ray-address needs --backend ray" in capsys.readouterr().err


def test_local_file_is_the_path_itself_off_ray(tmp_path):
    assert local_file(tmp_path / "a.pt") == str(tmp_path / "a.pt")


def test_a_missing_checkpoint_is_refused_before_anything_runs(tmp_path):
    with pytest.raises(ValueError, match="missing.pt does not exist"):
        backend_module._file_payload([str(tmp_path / "missing.pt")])


# ---------------------------------------------------------------------- ray
@pytest.fixture(scope="module")
def ray_cluster():
    """One local Ray of 2 CPUs for every Ray test of this module."""
    import ray
    from ray import cloudpickle

    for module in (sys.modules[__name__], backend_tasks):  # workers need not import tests/
        cloudpickle.register_pickle_by_value(module)
    backend_module.start_local_ray(2)
    yield backend_module.RayBackend()
    ray.shutdown()


@needs_ray
def test_ray_gives_the_local_results_and_reports_failures(ray_cluster):
    job = Job(square, {"offset": 1, "bad": 3}, describe=lambda t: f"task {t}")
    tasks = list(range(8))
    local_done, local_failures = collect(LocalBackend(1), job, tasks)
    with ray_cluster as backend:
        done, failures = collect(backend, job, tasks)
    assert done == local_done
    assert [str(f).splitlines()[0] for f in failures] == [str(f).splitlines()[0] for f in local_failures]


@needs_ray
def test_ray_ships_shared_objects_and_checkpoints_once_per_worker(ray_cluster, tmp_path):
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(os.urandom(1000))
    job = Job(where_am_i, {"ckpt": str(ckpt)}, files=(str(ckpt),), resources=Resources(cpus=1, memory_mb=64))
    with ray_cluster as backend:
        first = [r for _, r in backend.run(job, list(range(12)))]
        ckpt.write_bytes(os.urandom(1000))  # retrained: the next run must not read the old copy
        second = [r for _, r in backend.run(job, list(range(4)))]
    per_worker: dict[int, set] = {}
    for pid, shared_id, _, path, data in first:
        per_worker.setdefault(pid, set()).add(shared_id)
        assert path != str(ckpt) and Path(path).name == "model.pt"
    assert all(len(ids) == 1 for ids in per_worker.values())  # one copy of shared per worker
    loads = {pid: max(r[2] for r in first if r[0] == pid) - min(r[2] for r in first if r[0] == pid) for pid in per_worker}
    assert set(loads.values()) == {0}  # fetched on the worker's first task, never again in the run
    assert {r[4] for r in first} != {r[4] for r in second} and {r[4] for r in second} == {ckpt.read_bytes()}


@needs_ray
def test_a_killed_worker_is_retried_and_its_result_comes_back_once(ray_cluster, tmp_path):
    job = Job(die_once, {"marker": str(tmp_path / "died")})
    with ray_cluster as backend:
        done, failures = collect(backend, job, [0, 1, 2, 3])
    assert (tmp_path / "died").exists()  # the worker really was killed
    assert done == [(0, 0), (1, 1), (2, 2), (3, 3)] and failures == []


@needs_ray
def test_a_worker_that_keeps_dying_is_a_reported_failure(ray_cluster):
    job = Job(always_die, describe=lambda t: f"episode {t}")
    with backend_module.RayBackend(max_retries=1) as backend:
        done, failures = collect(backend, job, [7])
    assert done == [] and len(failures) == 1
    assert isinstance(failures[0], TaskFailure) and str(failures[0]).startswith("episode 7: ") and "its worker died 2 times" in str(failures[0])


# ---------------------------------------------------------------------- the runs on Ray
def comparable(records):
    """Records less their wall-clock timings, in a fixed order."""
    strip = lambda r: {k: ({m: v for m, v in r[k].items() if m != "forecast_ms"} if k == "metrics" else v)
                       for k, v in r.items() if k != "timings_ms"}
    return sorted(json.dumps(strip(r), sort_keys=True) for r in records)


def summary_rows(out: Path) -> list:
    """summary.json less the timing rows (their values are wall-clock)."""
    rows = json.loads((out / "summary.json").read_text())["rows"]
    return [r for r in rows if not r["metric"].endswith("_ms")]


def results_file(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]


class KillsItsWorkerOnce(ConstantVelocity):
    """Constant velocity that, the first time any copy of it forecasts, SIGKILLs its process."""

    name = "cv_killer"

    def __init__(self, marker: Path):
        super().__init__()
        self.marker = str(marker)

    def predict(self, inputs):
        if not os.path.exists(self.marker):
            Path(self.marker).touch()
            os.kill(os.getpid(), signal.SIGKILL)
        return super().predict(inputs)


OPEN_LOOP = dict(episodes=2, steps=55, seed=5, progress=False, env_kwargs={"image_size": [64, 32]})  # 55: scored samples


@needs_ray
def test_open_loop_eval_gives_the_same_records_and_summary_and_resumes(ray_cluster, tmp_path):
    local = evaluate(["Roundabout"], ["constant_velocity"], out=tmp_path / "local", **OPEN_LOOP)
    ray_run = evaluate(["Roundabout"], ["constant_velocity"], out=tmp_path / "ray", backend=ray_cluster, workers=2, **OPEN_LOOP)
    assert comparable(results_file(tmp_path / "ray")) == comparable(results_file(tmp_path / "local")) == comparable(local.records)
    assert summary_rows(tmp_path / "ray") == summary_rows(tmp_path / "local") and len(ray_run.records) == 4
    assert all(r["n_samples"] > 0 for r in local.records)
    # The driver stopped after one episode (a torn line behind it): the next run adds just the rest.
    lines = (tmp_path / "ray" / "results.jsonl").read_text().splitlines(keepends=True)
    (tmp_path / "ray" / "results.jsonl").write_text("".join(lines[:2]) + lines[2][:30])
    evaluate(["Roundabout"], ["constant_velocity"], out=tmp_path / "ray", backend=ray_cluster, **OPEN_LOOP)
    assert comparable(results_file(tmp_path / "ray")) == comparable(local.records)


@needs_ray
def test_closed_loop_eval_gives_the_same_records_and_summary(ray_cluster, tmp_path):
    run = lambda out, **kw: evaluate_closed_loop(["Highway"], ["constant_velocity", "none"], latencies=["none", 300],
                                                 episodes=1, steps=12, progress=False, out=out,
                                                 env_kwargs={"image_size": [64, 48], "highway_config": {"vehicles_count": 8}}, **kw)
    local = run(tmp_path / "local")
    run(tmp_path / "ray", backend=ray_cluster)
    assert comparable(results_file(tmp_path / "ray")) == comparable(local.records) and len(local.records) == 4
    assert summary_rows(tmp_path / "ray") == summary_rows(tmp_path / "local")


@needs_ray
def test_a_killed_workers_episode_is_recorded_exactly_once(ray_cluster, tmp_path):
    marker = tmp_path / "killed"
    ray_run = evaluate(["Roundabout"], [KillsItsWorkerOnce(marker)], out=tmp_path / "ray", backend=ray_cluster, **OPEN_LOOP)
    assert marker.exists()  # a worker died mid-episode
    local = evaluate(["Roundabout"], [KillsItsWorkerOnce(marker)], out=tmp_path / "local", **OPEN_LOOP)
    keys = [(r["scenario"], r["seed"], r["predictor"], r["protocol"]) for r in results_file(tmp_path / "ray")]
    assert len(keys) == len(set(keys)) == 4
    assert comparable(results_file(tmp_path / "ray")) == comparable(local.records) == comparable(ray_run.records)


class FailsAtSpeed(ConstantVelocity):
    """Raises where the ego drives fast: on Highway (25 m/s), never on Roundabout (8 m/s)."""

    name = "cv_fails_fast"

    def predict(self, inputs):
        if np.linalg.norm(inputs.history.velocity[0, -1]) > 15.0:
            raise ValueError("no forecast above 15 m/s")
        return super().predict(inputs)


@needs_ray
def test_a_failing_episode_is_reported_with_its_seed_and_the_rest_recorded(ray_cluster, tmp_path):
    with pytest.raises(TasksFailed, match=r"Highway episode 1 \(seed 6\): ValueError: no forecast above 15 m/s"):
        evaluate(["Roundabout", "Highway"], [FailsAtSpeed()], out=tmp_path, backend=ray_cluster, **{**OPEN_LOOP, "steps": 5})
    assert {(r["scenario"], r["seed"]) for r in results_file(tmp_path)} == {("Roundabout", 5), ("Roundabout", 6)}
    assert {r["scenario"] for r in json.loads((tmp_path / "summary.json").read_text())["rows"]} == {"Roundabout"}


def same_npz(a: Path, b: Path) -> bool:
    with np.load(a) as x, np.load(b) as y:
        return sorted(x.files) == sorted(y.files) and all(np.array_equal(x[k], y[k]) for k in x.files)


@needs_ray
def test_generate_cache_features_and_paper_table_match_the_local_backend(ray_cluster, tmp_path):
    spec = DatasetSpec(("Intersection",), episodes=2, max_steps=52, frame_stride=1,
                       env_options={"image_size": [64, 32], "ego": "autopilot"})
    for name, backend in (("local", "local"), ("ray", ray_cluster)):
        generate(tmp_path / name, spec, progress=False, backend=backend)
    shards = sorted(p.name for p in (tmp_path / "local").glob("*.npz"))
    assert len(shards) == 2 and shards == sorted(p.name for p in (tmp_path / "ray").glob("*.npz"))
    assert all(same_npz(tmp_path / "local" / n, tmp_path / "ray" / n) for n in shards)

    torch.manual_seed(0)
    cfg = tiny("maptr")
    ckpt = tmp_path / "maptr.pt"
    save_atomic({"format": MAP_FORMAT, "config": cfg.to_dict(), "model": MapModel(cfg).state_dict(), "step": 0}, ckpt)
    for name, backend in (("local", "local"), ("ray", ray_cluster)):
        cache_features(tmp_path / "local", tmp_path / name / "features" / "maptr", FeatureSpec(str(ckpt)), progress=False,
                       backend=backend)
    assert all(same_npz(tmp_path / "local" / "features" / "maptr" / n, tmp_path / "ray" / "features" / "maptr" / n)
               for n in shards)

    scores = {}
    for name, backend in (("local", "local"), ("ray", ray_cluster)):
        root = str(tmp_path / name)
        plan = TablePlan(train=root, val=None, test=root, configs=("maptr",), rows=("baseline", "unc"), seeds=1,
                         out=str(tmp_path / name / "table"), options={"steps": 2})
        results = build(plan, progress=False, backend=backend)
        scores[name] = {key: [r["episodes"] for r in records] for key, records in results.items()}
    assert list(scores["ray"]) == [(1.0, "maptr", "baseline"), (1.0, "maptr", "unc")]  # the plan's order
    assert scores["ray"] == scores["local"]


@needs_ray
def test_the_command_line_runs_eval_and_generate_on_ray(ray_cluster, tmp_path, capsys):
    assert cli.main(["eval", "--backend", "ray", "--scenarios", "Roundabout", "--predictors", "constant_velocity",
                     "--episodes", "2", "--steps", "3", "--out", str(tmp_path / "eval"), "--quiet", "--no-figures"]) == 0
    assert len(results_file(tmp_path / "eval")) == 4
    assert cli.main(["generate", "--backend", "ray", "--scenarios", "Roundabout", "--episodes", "2", "--steps", "3",
                     "--image-size", "64x32", "--out", str(tmp_path / "data"), "--quiet"]) == 0
    assert len(list((tmp_path / "data").glob("*.npz"))) == 2
