"""An evaluation's output folder: one writer at a time, checked writable before any work.

``OutputLock`` takes an exclusive, non-blocking ``flock`` on ``<out>/.lock``; the kernel
drops it when the process ends however it ends, so a killed run never leaves a stale
lock behind, and a second run on the same folder is refused at once instead of doing all
the work again and writing every record twice.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

LOCK_FILE = ".lock"


class OutputLock:
    def __init__(self, out_dir: str | Path):
        self.out_dir = Path(out_dir)
        self._fd: int | None = None

    def __enter__(self) -> "OutputLock":
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.out_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise ValueError(f"cannot write to the output folder {self.out_dir}: {err.strerror or err}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise ValueError(f"{self.out_dir} is being written by another run (pid {holder}); "
                             "wait for it or give this run its own --out") from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
