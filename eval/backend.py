"""Where a run's tasks execute: in this process, in local worker processes, or on Ray.

A run (an evaluation, a dataset, a feature cache, a table of training runs) is a list of
independent tasks and one module-level function ``fn(task, shared)``. ``shared`` holds
what every task uses (predictors, planners) and ``files`` the checkpoints they read; both
reach each worker once, not once per task. Results come back to the driver as tasks
finish, in any order, and the driver alone writes them, so resume and de-duplication stay
in one process whatever the backend.

``local`` is the behaviour bevenv always had: in-process with one worker, else a pool of
spawned processes that receive ``shared`` at start-up. ``ray`` submits one Ray task per
task with its declared :class:`Resources`; ``shared`` and the checkpoints' bytes go into
the object store once per run, and each worker process reads them on its first task (the
checkpoints written under a folder named by their SHA-256, so a retrained checkpoint is
never mistaken for the old one). A worker killed mid-task is retried by Ray
(``max_retries``); an exception raised by the task itself is not retried (the same seed
would raise again) but comes back as a :class:`TaskFailure`, as it does locally, and the
run goes on.
"""

from __future__ import annotations

import hashlib
import multiprocessing
import os
import re
import sys
import tempfile
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

from tqdm import tqdm

BACKENDS = ("local", "ray")
DEFAULT_RETRIES = 3  # Ray's own default for a task whose worker died


@dataclass(frozen=True)
class Resources:
    """What one task needs of a node; Ray schedules by it (the local backend runs one task
    per worker process whatever it declares)."""

    cpus: float = 1.0
    memory_mb: int = 0  # 0: not declared
    gpus: float = 0.0


@dataclass(frozen=True)
class Job:
    """A run's tasks' common part: the function, what it shares, what it needs."""

    fn: Callable[[Any, Mapping[str, Any]], Any]  # module-level, so workers can import it
    shared: Mapping[str, Any] = field(default_factory=dict)
    files: tuple[str, ...] = ()  # checkpoint paths the tasks read (through local_file)
    resources: Resources = Resources()
    describe: Callable[[Any], str] = repr  # how failures name a task (episode, seed, ...)


@dataclass(frozen=True)
class TaskFailure:
    """A task that raised (or whose worker kept dying); nothing of it was recorded."""

    where: str  # the task, as Job.describe names it
    error: str  # exception type and message

    def __str__(self) -> str:
        return f"{self.where}: {self.error}"


class TasksFailed(RuntimeError):
    """Raised by a run after its summary is written when some tasks failed; running the
    same command again retries just those (they were never recorded)."""

    def __init__(self, failures: Sequence[TaskFailure]):
        self.failures = list(failures)
        lines = "\n".join(f"  {f}" for f in self.failures)
        super().__init__(f"{len(self.failures)} task(s) failed and were not recorded (run again to retry them):\n{lines}")


def _error_text(err: BaseException) -> str:
    return f"{type(err).__name__}: {err}"


def _guarded(fn, task, shared) -> tuple[bool, Any]:
    """(True, result) or (False, error text): a task's exception must not end the run."""
    try:
        return True, fn(task, shared)
    except Exception as err:  # reported per task by the driver
        return False, _error_text(err) + "\n" + traceback.format_tb(err.__traceback__)[-1].rstrip()  # where it raised


# ---------------------------------------------------------------------- checkpoints on workers
_LOCAL_FILES: dict[str, str] = {}  # driver path -> this worker's copy (Ray workers only)


def local_file(path) -> str:
    """Where this process reads a file the driver named: its shipped copy on a Ray worker,
    the path itself elsewhere."""
    return _LOCAL_FILES.get(str(path), str(path))


def _file_payload(paths: Sequence[str]) -> dict[str, bytes]:
    out = {}
    for path in paths:
        if not Path(path).is_file():
            raise ValueError(f"{path} does not exist (a checkpoint the run needs)")
        out[str(path)] = Path(path).read_bytes()
    return out


def _materialize(files: Mapping[str, bytes]) -> dict[str, str]:
    """Write each shipped file under <tmp>/bevenv-files/<sha256>/<name>, once per machine."""
    mapping = {}
    for path, data in files.items():
        folder = Path(tempfile.gettempdir()) / "bevenv-files" / hashlib.sha256(data).hexdigest()
        target = folder / Path(path).name
        if not target.exists():
            folder.mkdir(parents=True, exist_ok=True)
            tmp = target.with_name(f"{target.name}.{os.getpid()}.tmp")
            tmp.write_bytes(data)
            os.replace(tmp, target)
        mapping[path] = str(target)
    return mapping


# ---------------------------------------------------------------------- local
_POOL_JOB: dict[str, Any] = {}


def _init_pool(fn, shared) -> None:
    _POOL_JOB.update(fn=fn, shared=shared)


def _run_in_pool(indexed: tuple[int, Any]) -> tuple[int, tuple[bool, Any]]:
    index, task = indexed
    return index, _guarded(_POOL_JOB["fn"], task, _POOL_JOB["shared"])


class LocalBackend:
    """In this process with one worker, else a pool of ``workers`` spawned processes."""

    name = "local"

    def __init__(self, workers: int = 1):
        self.workers = workers

    def __enter__(self) -> LocalBackend:
        return self

    def __exit__(self, *exc) -> None:
        pass

    def run(self, job: Job, tasks: Sequence) -> Iterator[tuple[Any, Any]]:
        """Yield (task, result or TaskFailure) as each task finishes."""
        tasks = list(tasks)
        if self.workers == 1 or len(tasks) <= 1:
            for task in tasks:
                yield task, _outcome(job, task, _guarded(job.fn, task, job.shared))
            return
        context = multiprocessing.get_context("spawn")
        with context.Pool(min(self.workers, len(tasks)), initializer=_init_pool, initargs=(job.fn, job.shared)) as pool:
            for index, result in pool.imap_unordered(_run_in_pool, enumerate(tasks)):
                yield tasks[index], _outcome(job, tasks[index], result)


def _outcome(job: Job, task, result: tuple[bool, Any]):
    ok, value = result
    return value if ok else TaskFailure(job.describe(task), value)


# ---------------------------------------------------------------------- ray
@dataclass(frozen=True)
class _Payload:
    shared: Mapping[str, Any]
    files: Mapping[str, bytes]


_WORKER_PAYLOAD: dict[str, Mapping[str, Any]] = {}  # object id -> shared, on a Ray worker
PAYLOAD_LOADS = {"count": 0}  # how often this process fetched a payload (tests read it)


def _shared_on_worker(box: list) -> Mapping[str, Any]:
    """The run's shared objects on this worker: fetched from the object store on the
    worker's first task of the run (the ref arrives boxed, so Ray does not resolve it per task)."""
    import ray

    ref = box[0]
    key = ref.hex()
    if key not in _WORKER_PAYLOAD:
        payload = ray.get(ref)
        _WORKER_PAYLOAD.clear()  # a long-lived worker keeps only the current run's
        _LOCAL_FILES.update(_materialize(payload.files))
        _WORKER_PAYLOAD[key] = payload.shared
        PAYLOAD_LOADS["count"] += 1
    return _WORKER_PAYLOAD[key]


def _ray_task(fn, task, box: list) -> tuple[bool, Any]:
    return _guarded(fn, task, _shared_on_worker(box))


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ValueError("--backend ray needs Ray: pip install 'bevenv[ray]'") from None
    return ray


RAY_OPTIONS: Mapping[str, Any] = {"include_dashboard": False, "log_to_driver": False}


def start_local_ray(cpus: int) -> None:
    """Start a local Ray of ``cpus`` CPUs for this process (``ray.shutdown()`` stops it)."""
    import ray

    ray.init(address="local", num_cpus=cpus, **RAY_OPTIONS)


class RayBackend:
    """One Ray task per task. ``address``: a cluster to join (``host:port``, or ``auto``
    for one started on this machine with ``ray start``); with ``None`` (the default) a
    running cluster is joined when there is one, else a local Ray of ``workers`` CPUs is
    started for the run and stopped after it. A Ray already initialised in this process is
    used as it is."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int = 1, max_retries: int = DEFAULT_RETRIES):
        _import_ray()  # missing Ray is said before any work
        self.address, self.workers, self.max_retries = address, workers, max_retries
        self._started = False

    def __enter__(self) -> RayBackend:
        import ray

        if ray.is_initialized():
            return self
        if self.address is None:
            try:
                ray.init(address="auto", **RAY_OPTIONS)
            except ConnectionError:
                start_local_ray(self.workers)
                self._started = True
        else:
            try:
                ray.init(address=self.address, **RAY_OPTIONS)
            except ConnectionError as err:
                raise ValueError(f"no Ray cluster at --ray-address {self.address} ({err}); "
                                 "start one with `ray start --head`, or leave --ray-address out") from None
        return self

    def __exit__(self, *exc) -> None:
        if self._started:
            import ray

            ray.shutdown()
            self._started = False

    def run(self, job: Job, tasks: Sequence) -> Iterator[tuple[Any, Any]]:
        """Submit every task, then yield (task, result or TaskFailure) as each finishes."""
        import ray

        tasks = list(tasks)
        if not tasks:
            return
        box = [ray.put(_Payload(dict(job.shared), _file_payload(job.files)))]
        res = job.resources
        remote = ray.remote(_ray_task).options(
            num_cpus=res.cpus, num_gpus=res.gpus, memory=res.memory_mb * 2**20 or None,
            max_retries=self.max_retries, retry_exceptions=False, name=job.fn.__name__)
        pending = {remote.remote(job.fn, task, box): task for task in tasks}
        while pending:
            ready, rest = ray.wait(list(pending), num_returns=1)
            if rest:  # everything else already done too: one wait per batch, not per task
                ready += ray.wait(rest, num_returns=len(rest), timeout=0)[0]
            for ref in ready:
                task = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayError as err:  # the worker died (retried max_retries times) or could not run it
                    yield task, TaskFailure(job.describe(task), _ray_error_text(err, self.max_retries))
                    continue
                yield task, _outcome(job, task, result)


def _ray_error_text(err: Exception, retries: int) -> str:
    """What went wrong, in one line: the cause Ray wraps, without its colour codes."""
    import ray

    cause = getattr(err, "cause", None) or err
    lines = [line for line in re.sub(r"\x1b\[[0-9;]*m", "", str(cause)).splitlines() if line.strip()]
    died = isinstance(err, (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError))
    return (f"its worker died {retries + 1} times: " if died else f"{type(cause).__name__}: ") + (lines[-1] if lines else "")


Backend = LocalBackend | RayBackend


def make_backend(name: str = "local", workers: int = 1, address: str | None = None) -> Backend:
    """A backend by name; ``address`` only means something to Ray."""
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; choose one of {', '.join(BACKENDS)}")
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if name == "local":
        if address is not None:
            raise ValueError("--ray-address needs --backend ray")
        return LocalBackend(workers)
    return RayBackend(address, workers)


def as_backend(backend: str | Backend, workers: int = 1, address: str | None = None) -> Backend:
    """A backend instance as given, or made from its name."""
    return make_backend(backend, workers, address) if isinstance(backend, str) else backend


# ---------------------------------------------------------------------- the driver's loop
class Progress:
    """One bar over every task of a run (whichever backend runs them); a failed task is
    printed as it happens, with what names it and its error, and kept for the end."""

    def __init__(self, total: int, desc: str, unit: str = "episode", enabled: bool = True, initial: int = 0):
        self.bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, disable=not enabled)
        self.failures: list[TaskFailure] = []

    def results(self, outcomes: Iterator[tuple[Any, Any]]) -> Iterator[tuple[Any, Any]]:
        """The (task, result) pairs that succeeded; the bar moves once the caller has
        handled each (written its records)."""
        for task, outcome in outcomes:
            if isinstance(outcome, TaskFailure):
                self.failures.append(outcome)
                tqdm.write(f"failed: {outcome}", file=sys.stderr)
            else:
                yield task, outcome
            self.bar.update()

    def skip(self, where: str, reason: str) -> None:
        """A task not run because one it depends on failed: a failure of its own."""
        self.failures.append(TaskFailure(where, reason))
        tqdm.write(f"failed: {self.failures[-1]}", file=sys.stderr)
        self.bar.update()

    def close(self) -> None:
        self.bar.close()

    def raise_failures(self) -> None:
        """TasksFailed when some task failed (call it once what did finish is written)."""
        if self.failures:
            raise TasksFailed(self.failures)


def add_backend_arguments(parser) -> None:
    """``--backend`` and ``--ray-address`` (with the command's own ``--workers``)."""
    parser.add_argument("--backend", choices=BACKENDS, default="local",
                        help="where tasks run: local processes (default) or a Ray cluster (pip install 'bevenv[ray]')")
    parser.add_argument("--ray-address", default=None,
                        help="with --backend ray: the cluster to join (host:port or auto); default: a running "
                             "cluster when there is one, else a local Ray of --workers CPUs started for the run")
