"""Evaluation episodes side by side with batched perception (``bevenv eval --batch-envs N``).

N episodes run at once, each in its own thread with its own env, predictor copies and a
:class:`bevenv.agents.perception.batch.SlotPerception`; each step, the map model encodes (and
decodes) all running episodes in one batched call. Episodes are independent, so each gives
the records one episode at a time gives (the BEV to float rounding: batched convolutions
sum in another order; tested). Threads hand the GIL back inside torch, so a batch may use
more than one core: compare episodes per CPU minute as well as per minute.
"""

from __future__ import annotations

import copy
import queue
import threading
from typing import Iterator, Mapping

from ..predictor import Predictor
from .runner import EpisodeTask, load_perception, run_episode


def run_tasks_batched(tasks: list[EpisodeTask], predictors: Mapping[str, Predictor], batch_envs: int) -> Iterator[list[dict]]:
    """Yield each task's records as it finishes, ``batch_envs`` episodes at a time, sharing
    one batched map model (``tasks`` must name the same perception checkpoint)."""
    from ..agents.perception.batch import BatchedPerception

    checkpoints = {t.perception for t in tasks}
    if len(checkpoints) != 1 or None in checkpoints:
        raise ValueError(f"batched episodes share one perception checkpoint; the tasks name {sorted(map(str, checkpoints))}")
    shared = BatchedPerception(load_perception(checkpoints.pop()))
    todo: queue.Queue = queue.Queue()
    for task in tasks:
        todo.put(task)
    done: queue.Queue = queue.Queue()

    def worker(slot: int) -> None:
        own = {name: copy.deepcopy(p) for name, p in predictors.items()}  # predictors may keep per-episode state
        view = shared.slot(slot)
        first = True
        while True:
            try:
                task = todo.get_nowait()
            except queue.Empty:
                shared.leave(slot)  # (only a slot joined in advance that found no task)
                return
            if not first:
                shared.join(slot)
            first = False
            try:
                done.put(run_episode(task, {n: own[n] for n in task.predictors}, perception=view))
            except BaseException as err:
                done.put(err)
            finally:
                shared.leave(slot)

    threads = [threading.Thread(target=worker, args=(i,), daemon=True) for i in range(min(batch_envs, len(tasks)))]
    for i in range(len(threads)):  # joined before any starts, so the first step is one batch too
        shared.join(i)
    for t in threads:
        t.start()
    for _ in tasks:
        out = done.get()
        if isinstance(out, BaseException):
            raise out
        yield out
    for t in threads:
        t.join()
