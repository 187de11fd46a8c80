"""Task functions for tests/test_backend.py, in a module light enough for spawned workers to import."""

from __future__ import annotations

import os
import signal
from pathlib import Path

from bevenv.eval import backend as backend_module
from bevenv.eval.backend import local_file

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
