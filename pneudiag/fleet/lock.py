"""One report at a time per history: an advisory lock (flock) on ``HISTORY.lock``.

The kernel releases a flock when its process ends, however it ends, so a crashed run never
leaves a stale lock behind; the file only records who holds it, for the message.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path


class Busy(Exception):
    def __init__(self, path: Path, holder: str):
        self.path, self.holder = path, holder
        super().__init__(f"another pneudiag report is running on this history ({holder}; lock {path})")


class RunLock:
    def __init__(self, history_path: str | Path):
        self.path = Path(str(history_path) + ".lock")
        self.fh = None

    def __enter__(self) -> "RunLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(self.path, "a+")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "pid unknown"
            fh.close()
            raise Busy(self.path, holder) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}\n")
        fh.flush()
        self.fh = fh
        return self

    def __exit__(self, *exc) -> None:
        if self.fh is not None:
            self.fh.seek(0)
            self.fh.truncate()
            fcntl.flock(self.fh.fileno(), fcntl.LOCK_UN)
            self.fh.close()
            self.fh = None
