"""Finding the logs of a report and naming them by content.

PATH arguments are files, folders (searched recursively for .csv, .parquet and .mat logs) or
glob patterns (``'logs/**/*.csv'``, quoted so that cron or systemd, which do not expand
them, pass them through). A file is named by the SHA-256 of its bytes; the history's stat
cache (path, size, mtime) spares re-reading files that did not change.
"""

from __future__ import annotations

import glob
import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

from ..analysis import LOG_SUFFIXES

_GLOB_CHARS = set("*?[")


@dataclass(frozen=True)
class Found:
    path: str
    size: int
    mtime: float
    mtime_ns: int


@dataclass(frozen=True)
class Missing:
    path: str
    reason: str


def find_logs(paths: list[str]) -> tuple[list[Found], list[Missing]]:
    """The logs PATHs name, each once, sorted; and the PATHs that name nothing."""
    files: dict[str, None] = {}
    missing: list[Missing] = []
    for arg in map(str, paths):
        p = Path(arg)
        if p.is_dir():
            hits = sorted(str(f) for f in p.rglob("*") if f.is_file() and f.suffix.lower() in LOG_SUFFIXES)
        elif p.exists():
            hits = [arg]
        elif _GLOB_CHARS & set(arg):
            hits = sorted(h for h in glob.glob(arg, recursive=True) if Path(h).is_file())
            if not hits:
                missing.append(Missing(arg, "the pattern matches no file"))
        else:
            missing.append(Missing(arg, "no such file or folder"))
            hits = []
        for h in hits:
            files.setdefault(os.path.normpath(h))
    out = []
    for f in files:
        try:
            st = os.stat(f)
        except OSError as exc:
            missing.append(Missing(f, f"cannot read: {exc.strerror or exc}"))
            continue
        out.append(Found(f, st.st_size, st.st_mtime, st.st_mtime_ns))
    return out, missing


def content_hash(path: str, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()
