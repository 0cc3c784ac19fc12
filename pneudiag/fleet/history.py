"""The fleet's history: one SQLite database (standard library, WAL mode).

The report process is its only writer; each analysed file is one transaction, committed as
its result arrives, so an interrupted run keeps everything it finished and the next run does
the rest. Logs are keyed by content hash and the configuration they were analysed with
(pneudiag version, rigs, rules, reader options: :attr:`ReportConfig.config_hash`), never by
file name: a renamed or copied log is not analysed again.

Tables:
  logs        one row per (content_hash, config_hash): file, size, time span and its source,
              status (ok | unreadable) and reason, version, rules hash, when analysed
  results     one row per log and actuator: rig, rig hash, verdict, error, mode, faults (JSON),
              notes (JSON)
  indicators  one row per log, actuator and indicator: value, standard deviation, and whether
              another fault explained the log better (confounded: left out of trends)
  repairs     actuator, when repaired (Unix s), when recorded, note
  files       path, size, mtime_ns -> content hash: a rerun hashes only files that changed
"""

from __future__ import annotations

import json
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

from ..errors import UsageError
from .tasks import ActuatorRecord, FileRecord

SCHEMA_VERSION = "1"

_DDL = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS logs (
  id INTEGER PRIMARY KEY,
  content_hash TEXT NOT NULL, config_hash TEXT NOT NULL,
  file TEXT NOT NULL, size INTEGER NOT NULL, mtime REAL NOT NULL,
  time_start REAL, time_end REAL, time_source TEXT NOT NULL,
  status TEXT NOT NULL, error TEXT,
  version TEXT NOT NULL, rules_hash TEXT NOT NULL, analysed_at REAL NOT NULL,
  UNIQUE (content_hash, config_hash)
);
CREATE TABLE IF NOT EXISTS results (
  log_id INTEGER NOT NULL REFERENCES logs(id) ON DELETE CASCADE,
  actuator TEXT NOT NULL, rig_name TEXT NOT NULL, rig_hash TEXT NOT NULL,
  verdict TEXT NOT NULL, error TEXT, mode TEXT NOT NULL, faults TEXT NOT NULL, notes TEXT NOT NULL,
  PRIMARY KEY (log_id, actuator)
);
CREATE TABLE IF NOT EXISTS indicators (
  log_id INTEGER NOT NULL REFERENCES logs(id) ON DELETE CASCADE,
  actuator TEXT NOT NULL, name TEXT NOT NULL, value REAL NOT NULL, std REAL, confounded INTEGER NOT NULL,
  PRIMARY KEY (log_id, actuator, name)
);
CREATE TABLE IF NOT EXISTS repairs (
  id INTEGER PRIMARY KEY, actuator TEXT NOT NULL, at REAL NOT NULL, recorded_at REAL NOT NULL, note TEXT
);
CREATE TABLE IF NOT EXISTS files (
  path TEXT PRIMARY KEY, size INTEGER NOT NULL, mtime_ns INTEGER NOT NULL, content_hash TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS logs_content ON logs (content_hash);
"""

NO_ACTUATOR = ""  # SQLite keys cannot be NULL in a primary key; an unnamed actuator is stored as ""


@dataclass
class StoredLog:
    id: int
    content_hash: str
    config_hash: str
    file: str
    time_start: float | None
    time_end: float | None
    time_source: str
    status: str
    error: str | None
    version: str
    analysed_at: float


class History:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.db = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")  # WAL: durable at checkpoints, never corrupt
            self.db.execute("PRAGMA foreign_keys=ON")
            self.db.executescript(_DDL)
            row = self.db.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
        except sqlite3.DatabaseError as exc:
            raise UsageError(f"{self.path}: not a pneudiag history database ({exc})") from None
        if row is None:
            self.db.execute("INSERT INTO meta VALUES ('schema', ?)", (SCHEMA_VERSION,))
        elif row[0] != SCHEMA_VERSION:
            raise UsageError(f"{self.path}: history schema {row[0]}, this pneudiag reads {SCHEMA_VERSION}")

    def close(self) -> None:
        self.db.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- the stat cache ------------------------------------------------------------------------
    def cached_hash(self, path: str, size: int, mtime_ns: int) -> str | None:
        row = self.db.execute("SELECT content_hash FROM files WHERE path=? AND size=? AND mtime_ns=?",
                              (path, size, mtime_ns)).fetchone()
        return row[0] if row else None

    def remember_hashes(self, rows: list[tuple[str, int, int, str]]) -> None:
        with self.db:
            self.db.execute("BEGIN")
            self.db.executemany("INSERT OR REPLACE INTO files VALUES (?, ?, ?, ?)", rows)

    # -- logs -------------------------------------------------------------------------------------
    def known(self, config_hash: str) -> set[str]:
        """Content hashes already analysed with this configuration."""
        return {r[0] for r in self.db.execute("SELECT content_hash FROM logs WHERE config_hash=?", (config_hash,))}

    def store(self, rec: FileRecord) -> None:
        """One file's record, in one transaction (replacing an earlier one of the same content and configuration)."""
        with self.db:
            self.db.execute("BEGIN")
            self.db.execute("DELETE FROM logs WHERE content_hash=? AND config_hash=?", (rec.content_hash, rec.config_hash))
            cur = self.db.execute(
                "INSERT INTO logs (content_hash, config_hash, file, size, mtime, time_start, time_end, time_source, "
                "status, error, version, rules_hash, analysed_at) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (rec.content_hash, rec.config_hash, rec.path, rec.size, rec.mtime, rec.time_start, rec.time_end,
                 rec.time_source, rec.status, rec.error, rec.version, rec.rules_hash, time.time()))
            log_id = cur.lastrowid
            for a in rec.actuators:
                name = a.actuator if a.actuator is not None else NO_ACTUATOR
                self.db.execute("INSERT INTO results VALUES (?,?,?,?,?,?,?,?,?)",
                                (log_id, name, a.rig_name, a.rig_hash, a.verdict, a.error, a.mode,
                                 json.dumps(a.faults), json.dumps(a.notes)))
                self.db.executemany("INSERT INTO indicators VALUES (?,?,?,?,?,?)",
                                    [(log_id, name, n, v, s if s == s else None, int(c)) for n, v, s, c in a.indicators])

    def rename(self, seen: dict[str, str]) -> None:
        """Record the name each known content (hash -> path) was last seen under."""
        with self.db:
            self.db.execute("BEGIN")
            self.db.executemany("UPDATE logs SET file=? WHERE content_hash=? AND file<>?",
                                [(p, h, p) for h, p in seen.items()])

    def current_logs(self, config_hash: str) -> list[StoredLog]:
        """One analysis per content: the one with ``config_hash`` where there is one, else the newest.

        A log analysed by an older version or rig and no longer on disk stays in the report."""
        rows = self.db.execute(
            "SELECT id, content_hash, config_hash, file, time_start, time_end, time_source, status, error, version, "
            "analysed_at FROM logs ORDER BY content_hash, (config_hash = ?) DESC, analysed_at DESC", (config_hash,))
        out, seen = [], set()
        for r in rows:
            if r[1] in seen:
                continue
            seen.add(r[1])
            out.append(StoredLog(*r))
        return out

    def actuator_records(self, log_ids: list[int]) -> dict[int, list[ActuatorRecord]]:
        out: dict[int, list[ActuatorRecord]] = {i: [] for i in log_ids}
        if not log_ids:
            return out
        ind: dict[tuple[int, str], list] = {}
        for chunk in _chunks(log_ids, 500):
            marks = ",".join("?" * len(chunk))
            for log_id, act, name, value, std, conf in self.db.execute(
                    f"SELECT log_id, actuator, name, value, std, confounded FROM indicators WHERE log_id IN ({marks})", chunk):
                ind.setdefault((log_id, act), []).append((name, value, std if std is not None else float("nan"), bool(conf)))
            for r in self.db.execute(
                    f"SELECT log_id, actuator, rig_name, rig_hash, verdict, error, mode, faults, notes FROM results "
                    f"WHERE log_id IN ({marks}) ORDER BY log_id, actuator", chunk):
                out[r[0]].append(ActuatorRecord(r[1] if r[1] != NO_ACTUATOR else None, r[2], r[3], r[4], r[5], r[6],
                                                json.loads(r[7]), ind.get((r[0], r[1]), []), json.loads(r[8])))
        return out

    # -- repairs ----------------------------------------------------------------------------------
    def add_repair(self, actuator: str, at: float, note: str | None = None) -> None:
        with self.db:
            self.db.execute("INSERT INTO repairs (actuator, at, recorded_at, note) VALUES (?,?,?,?)",
                            (actuator, at, time.time(), note))

    def repairs(self) -> dict[str, list[float]]:
        out: dict[str, list[float]] = {}
        for act, at in self.db.execute("SELECT actuator, at FROM repairs ORDER BY at"):
            out.setdefault(act, []).append(at)
        return out


def _chunks(xs, n):
    for i in range(0, len(xs), n):
        yield xs[i:i + n]
