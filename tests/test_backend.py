"""Execution backends: local and Ray give the same results; failures, retries, shipping.

The Ray tests share one local Ray of 2 CPUs (started once for this module) and are
skipped, saying why, where Ray is not installed (``pip install -e '.[ray]'``).
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

import pytest

from bevenv.eval import backend as backend_module
from bevenv.eval.backend import Job, LocalBackend, Progress, Resources, TaskFailure, TasksFailed, local_file, make_backend

needs_ray = pytest.mark.skipif(not backend_module.ray_available(), reason="Ray is not installed (pip install 'bevenv[ray]')")


# ---------------------------------------------------------------------- task functions
def square(task, shared):
    if task == shared.get("bad"):
        raise ValueError(f"no square for {task}")
    return task * task + shared.get("offset", 0)


def where_am_i(task, shared):
    """The worker's pid, which copy of ``shared`` it holds, how often it fetched one, and
    the bytes of the checkpoint it was shipped."""
    return os.getpid(), id(shared), backend_module.PAYLOAD_LOADS["count"], local_file(shared["ckpt"]), \
        Path(local_file(shared["ckpt"])).read_bytes()


def die_once(task, shared):
    """The first attempt of task 1 kills its own worker (SIGKILL: no clean-up, as an OOM kill)."""
    marker = Path(shared["marker"])
    if task == 1 and not marker.exists():
        marker.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return task


def always_die(task, shared):
    os.kill(os.getpid(), signal.SIGKILL)


def collect(backend, job, tasks):
    progress = Progress(len(tasks), "test", enabled=False)
    done = sorted(progress.results(backend.run(job, tasks)))
    progress.close()
    return done, progress.failures


# ---------------------------------------------------------------------- local
@pytest.mark.parametrize("workers", [1, 2])
def test_local_failure_is_reported_and_the_run_goes_on(workers):
    job = Job(square, {"offset": 1, "bad": 3}, describe=lambda t: f"task {t}")
    done, failures = collect(LocalBackend(workers), job, [1, 2, 3, 4])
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

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers need not import tests/
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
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
    assert isinstance(failures[0], TaskFailure) and str(failures[0]).startswith("episode 7: ") and "after 1 retries" in str(failures[0])
