"""Batched map perception across environments: one encoder and one decoder call per step.

Environments stepped side by side (one thread each, see :mod:`bevenv.eval.batched`) each get
a :class:`SlotPerception` of one shared :class:`BatchedPerception`: a
:class:`bevenv.perception.Perception` whose temporal memory is its own slot of one
:class:`.runtime.MapPerception`. A slot's ``encode``/``decode`` waits until every
environment still running has asked for its own, then all are answered by one batched call
(``MapPerception.encode_many`` / ``decode_many``). Results per environment equal one
environment at a time to float rounding (tested); an environment that finishes its
episode stops being waited for.
"""

from __future__ import annotations

import threading

import numpy as np

from bevenv.types import CameraFrame, VectorMap

from .runtime import MapPerception


class BatchedPerception:
    def __init__(self, perception: MapPerception):
        self.perception = perception
        self._cond = threading.Condition()
        self._active: set[int] = set()
        self._pending: dict[int, tuple[str, tuple]] = {}  # slot -> (stage, arguments)
        self._answers: dict[int, object] = {}
        self.calls = {"encode": 0, "decode": 0}  # batched calls made
        self.items = {"encode": 0, "decode": 0}  # environment requests they answered

    def slot(self, index: int) -> "SlotPerception":
        return SlotPerception(self, index)

    def join(self, slot: int) -> None:
        """``slot`` runs an episode now: batches wait for it."""
        with self._cond:
            self._active.add(slot)

    def leave(self, slot: int) -> None:
        """``slot`` finished: batches stop waiting for it."""
        with self._cond:
            self._active.discard(slot)
            self._flush_if_complete()

    def ask(self, slot: int, stage: str, args: tuple):
        with self._cond:
            if slot not in self._active:
                raise RuntimeError(f"slot {slot} asked for {stage} outside an episode (join it first)")
            self._pending[slot] = (stage, args)
            self._flush_if_complete()
            while slot not in self._answers:
                self._cond.wait()
            answer = self._answers.pop(slot)
        if isinstance(answer, BaseException):
            raise answer
        return answer

    def _flush_if_complete(self) -> None:
        """With the lock held: once every running slot waits, answer them all, one batched
        call per stage."""
        if not self._pending or not self._active <= set(self._pending):
            return
        pending, self._pending = self._pending, {}
        for stage in ("encode", "decode"):
            slots = [s for s, (st, _) in pending.items() if st == stage]
            if not slots:
                continue
            try:
                if stage == "encode":
                    out = self.perception.encode_many([pending[s][1][0] for s in slots], [pending[s][1][1] for s in slots], slots)
                else:
                    out = self.perception.decode_many([pending[s][1][0] for s in slots])
            except Exception as err:  # every waiting slot gets the error, none hangs
                out = [err] * len(slots)
            self.calls[stage] += 1
            self.items[stage] += len(slots)
            self._answers.update(zip(slots, out))
        self._cond.notify_all()


class SlotPerception:
    """One environment's Perception inside a :class:`BatchedPerception`."""

    def __init__(self, batch: BatchedPerception, index: int):
        self.batch, self.index = batch, index

    def __getattr__(self, name: str):  # name, cfg, map_classes, fingerprint ... of the shared model
        if name.startswith("_") or name == "batch":
            raise AttributeError(name)
        return getattr(self.batch.perception, name)

    def reset(self) -> None:
        self.batch.perception.reset_slot(self.index)

    def encode(self, cameras: CameraFrame, ego_pose: np.ndarray) -> np.ndarray:
        return self.batch.ask(self.index, "encode", (cameras, ego_pose))

    def decode(self, bev: np.ndarray) -> VectorMap:
        return self.batch.ask(self.index, "decode", (bev,))
