"""What every training loop here shares: the schedule, deterministic batches, stopping, logs.

- :func:`warmup_cosine`: linear warm-up then cosine decay to ``min_ratio`` of the peak.
- :func:`batch_indices`: the items of step s are a function of (seed, s), one fixed
  permutation per epoch, so a resumed run sees exactly the batches it would have.
- :func:`stop_on_sigterm`: ``kill PID`` stops after the current step, checkpoint written.
- :func:`cut_log`: on resume the CSV log is cut back to the checkpoint's step.
- :func:`train_loop`: the loop itself (time budget, SIGTERM, bar, logs, checkpoints), around
  each trainer's own step.
"""

from __future__ import annotations

import csv
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch
from tqdm import tqdm


def warmup_cosine(step: int, lr: float, warmup: int, steps: int, min_ratio: float) -> float:
    if step < warmup:
        return lr * (step + 1) / warmup
    t = (step - warmup) / max(1, steps - warmup)
    return lr * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * min(t, 1.0))))


@lru_cache(maxsize=4)
def _epoch_perm(n: int, seed: int, epoch: int) -> np.ndarray:
    g = torch.Generator().manual_seed(seed * 100_003 + epoch)
    return torch.randperm(n, generator=g).numpy()


def batch_indices(n: int, step: int, batch_size: int, seed: int, pool: np.ndarray | None = None) -> list[int]:
    """The items of step ``step``: consecutive slices of one permutation per epoch of
    ``pool`` (item indices, repeats allowed; default every item once)."""
    size = n if pool is None else len(pool)
    epoch, pos = np.divmod(np.arange(step * batch_size, (step + 1) * batch_size), size)
    out = np.empty(batch_size, np.int64)
    for e in np.unique(epoch):  # one or two epochs per batch (more only when the batch outnumbers the items)
        here = epoch == e
        out[here] = _epoch_perm(size, seed, int(e))[pos[here]]
    return (out if pool is None else np.asarray(pool)[out]).tolist()


@contextmanager
def stop_on_sigterm() -> Iterator[dict]:
    """A flag set by SIGTERM (``kill PID``) while inside: loops stop after the current step.
    The previous handler comes back on leaving, so the process is killable again."""
    import signal
    import threading

    flag = {"stop": False}
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum, frame):
        flag["stop"] = True

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGTERM, previous)


def cut_log(path: Path, step: int, fields: list[str]) -> None:
    if not path.exists():
        return
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        w.writerows(rows)


def start_run(out_dir, threads: int, seed: int) -> tuple[Path, Path, Path]:
    """Make the run folder, set the thread pool and seed the weights: (folder, checkpoint, log)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, threads))
    torch.manual_seed(seed)
    return out_dir, out_dir / "checkpoint.pt", out_dir / "log.csv"


def restore(ckpt: dict, model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> tuple[int, float]:
    """Load a training checkpoint's weights, optimizer and RNG state; (step, training seconds)."""
    model.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    torch.set_rng_state(ckpt["rng"])
    return int(ckpt["step"]), float(ckpt["train_seconds"])


def training_state(model: torch.nn.Module, optimizer: torch.optim.Optimizer, step: int, train_seconds: float) -> dict:
    """What :func:`restore` needs, for a checkpoint."""
    return {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
            "train_seconds": train_seconds, "rng": torch.get_rng_state()}


def open_log(path: Path, fields: list[str], step: int):
    """(file, csv writer): a fresh log at step 0, else the old one cut back to ``step``."""
    fresh = step == 0 or not path.exists()
    if not fresh:
        cut_log(path, step, fields)
    f = open(path, "w" if fresh else "a", newline="")
    log = csv.DictWriter(f, fields)
    if fresh:
        log.writeheader()
    return f, log


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr


@dataclass
class LoopState:
    step: int = 0
    train_seconds: float = 0.0  # time spent in steps, summed over every session of the run
    stopped_for_time: bool = False
    interrupted: bool = False  # stopped by SIGTERM
    converged: bool = False  # stopped by ``after_step`` (e.g. validation patience)


def train_loop(state: LoopState, *, steps: int, max_minutes: float | None, log_every: int, ckpt_every: int,
               one_step: Callable[[int], dict], log_row: Callable[[LoopState, dict, float], None],
               save: Callable[[], None], desc: str, progress: bool, items_per_step: int | None = None,
               after_step: Callable[[LoopState, dict], bool] | None = None) -> LoopState:
    """Run ``one_step(step) -> logs`` (with a ``loss`` entry) until ``steps``, the time budget,
    a SIGTERM or ``after_step(state, logs)`` returning True (it may add entries to ``logs``,
    and a step it adds ``val`` to is logged); time each step, move the progress bar (with
    items/s when ``items_per_step`` is given), call ``log_row(state, logs, seconds per step
    since the last row)`` every ``log_every`` steps, and ``save`` every ``ckpt_every`` steps
    and at the end, whatever ends the loop."""
    with stop_on_sigterm() as sigterm:
        bar = tqdm(total=steps, initial=state.step, desc=desc, unit="step", disable=not progress)
        window = [0, 0.0]  # steps and their seconds since the last log row
        try:
            while state.step < steps and not sigterm["stop"] and not state.converged:
                if max_minutes is not None and state.train_seconds >= 60.0 * max_minutes:
                    state.stopped_for_time = True
                    break
                t0 = time.perf_counter()
                logs = one_step(state.step)
                dt = time.perf_counter() - t0
                state.train_seconds += dt
                state.step += 1
                window[0] += 1
                window[1] += dt
                if after_step is not None:
                    state.converged = after_step(state, logs)
                bar.update()
                rate = {} if items_per_step is None else {"samples/s": f"{items_per_step * window[0] / window[1]:.0f}"}
                bar.set_postfix(loss=f"{logs['loss']:.3f}", **rate, **({"val": f"{logs['val']:.3f}"} if "val" in logs else {}))
                if state.step % log_every == 0 or state.step == steps or "val" in logs:
                    log_row(state, logs, window[1] / window[0])
                    window = [0, 0.0]
                if state.step % ckpt_every == 0:
                    save()
        finally:
            save()
            bar.close()
    state.interrupted = sigterm["stop"]
    return state


def checkpoint_fingerprint(source, ckpt: dict) -> dict:
    """What a loaded model came from, for result fingerprints: where it was read from and
    its content hash (``content_sha256``, the one checkpoints/README.md lists)."""
    from .perception.checkpoint import checkpoint_hash

    return {"checkpoint": str(source) if isinstance(source, (str, Path)) else "in memory",
            "checkpoint_sha256": checkpoint_hash(ckpt)}
