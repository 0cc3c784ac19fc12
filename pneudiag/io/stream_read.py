"""Reading a large log in chunks, so that `analyze` runs in memory independent of its length.

CSV: the head (metadata and header) is parsed as io.csv_log does, then pyarrow's streaming
CSV reader yields record batches of the body. Parquet: the file's row batches. Each chunk is
turned into SI arrays per actuator with the same column rules (io.mapping) and units as the
whole-file readers, and time is checked to be finite and strictly increasing across chunks,
with the same messages. `.mat` files are read whole (MATLAB stores a variable in one piece).

What the whole-file path does and this one does not: recognise a pressure-decay leak test
(it needs the whole record: logs above ``STREAM_MIN_BYTES`` are operation logs), refuse an
irregularly sampled log (the stream engine restarts its filter at time gaps instead), and
list every run of missing cells (the engine masks them and counts them).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pneudiag.errors import LogError
from pneudiag.io.mapping import ColumnSpec, SourceColumns, resolve_columns
from pneudiag.io.read import ReadOptions, default_actuator

STREAM_MIN_BYTES = 16 << 20  # smaller logs (about 250 000 samples of five channels) are read whole
CSV_BLOCK_BYTES = 1 << 20
PARQUET_BATCH_ROWS = 131_072


@dataclass
class ChunkedLog:
    path: str
    metadata: dict[str, str]
    specs: list[ColumnSpec]  # time first
    notes: list[str] = field(default_factory=list)
    total_bytes: int = 0
    kind: str = "csv"
    _head_end: int = 0
    _delimiter: str = ","
    _labels: list[str] = field(default_factory=list)
    _first_line: int = 1

    @property
    def actuators(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for s in self.specs[1:]:
            out.setdefault(s.actuator, []).append(s.channel)
        return out

    def chunks(self, prefetch: bool = True) -> Iterator[tuple[np.ndarray, dict[str, dict[str, np.ndarray]], int]]:
        """(time (k,) s, per actuator its channels in SI, bytes or rows read so far).

        With ``prefetch`` the next chunks are read and parsed on a thread while the caller works
        on this one: pyarrow parses without the interpreter's lock and the engine's kernels run
        without it too, so the reading takes a second core instead of adding to the time."""
        if prefetch:
            yield from _prefetched(self.chunks(prefetch=False))
            return
        last = -np.inf
        row0 = 0
        for columns, done in (self._csv_batches() if self.kind == "csv" else self._parquet_batches()):
            t_raw = columns[self.specs[0].index]
            bad = np.flatnonzero(~np.isfinite(t_raw))
            if len(bad):
                raise LogError(self.path, self._row(row0 + int(bad[0])), "time is empty or not a finite number")
            t = np.asarray(self.specs[0].unit.to_si(t_raw), dtype=float)
            back = np.flatnonzero(np.diff(np.concatenate([[last], t])) <= 0)
            if len(back):
                k = int(back[0])
                raise LogError(self.path, self._row(row0 + k), "time not strictly increasing")
            last = float(t[-1])
            per: dict[str, dict[str, np.ndarray]] = {}
            for s in self.specs[1:]:
                v = np.asarray(s.unit.to_si(columns[s.index]), dtype=float)
                if np.isinf(v).any():
                    raise LogError(self.path, self._row(row0 + int(np.flatnonzero(np.isinf(v))[0])) + f", {s.column}",
                                   "not a finite number")
                per.setdefault(s.actuator, {})[s.channel] = v
            row0 += len(t)
            yield t, per, done

    def _row(self, k: int) -> str:
        return f"line {self._first_line + k}" if self.kind == "csv" else f"row {k + 1}"

    def _csv_batches(self):
        import pyarrow as pa
        import pyarrow.csv as pa_csv

        wanted = sorted({s.index for s in self.specs})
        names = [f"c{i}" for i in range(len(self._labels))]
        pool = pa.default_memory_pool()
        f = open(self.path, "rb")
        try:
            f.seek(self._head_end)
            reader = pa_csv.open_csv(
                f,
                read_options=pa_csv.ReadOptions(column_names=names, block_size=CSV_BLOCK_BYTES),
                parse_options=pa_csv.ParseOptions(delimiter=self._delimiter),
                convert_options=pa_csv.ConvertOptions(column_types={names[i]: pa.float64() for i in wanted},
                                                      include_columns=[names[i] for i in wanted]),
            )
            while True:
                try:
                    batch = reader.read_next_batch()
                except StopIteration:
                    return
                except pa.ArrowInvalid as exc:
                    raise LogError(self.path, None, f"not a number or a ragged row: {str(exc).splitlines()[0]}") from None
                cols = {i: np.array(batch.column(names[i]).to_numpy(zero_copy_only=False), dtype=float) for i in wanted}
                del batch
                pool.release_unused()  # arrow's allocator keeps freed blocks: hand them back, so memory stays flat
                yield cols, f.tell()
        finally:
            f.close()

    def _parquet_batches(self):
        import pyarrow.parquet as pq

        pf = pq.ParquetFile(self.path)
        done = 0
        wanted = sorted({s.index for s in self.specs})
        for batch in pf.iter_batches(batch_size=PARQUET_BATCH_ROWS, columns=[self._labels[i] for i in wanted]):
            cols = {}
            for i in wanted:
                c = batch.column(self._labels[i]).to_numpy(zero_copy_only=False)
                try:
                    cols[i] = np.asarray(c, dtype=float)
                except (TypeError, ValueError):
                    raise LogError(self.path, f"column '{self._labels[i]}'", "holds values that are not numbers") from None
            done += batch.num_rows
            yield cols, done


_PREFETCH_DEPTH = 2  # chunks read ahead (each ~1 MiB of CSV): memory stays bounded
_DONE = object()


def _prefetched(it: Iterator):
    """``it``'s items, produced on a thread ``_PREFETCH_DEPTH`` ahead; its exception re-raised here.
    If the consumer stops early (an error, a closed generator), the thread is told to stop."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=_PREFETCH_DEPTH)
    stop = threading.Event()

    def produce() -> None:
        try:
            for item in it:
                while not stop.is_set():
                    try:
                        q.put((item, None), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    break
            else:
                q.put((_DONE, None))
        except BaseException as exc:  # handed to the consumer, raised there
            q.put((_DONE, exc))
        finally:
            close = getattr(it, "close", None)
            if close is not None and stop.is_set():
                close()

    worker = threading.Thread(target=produce, name="pneudiag-read-ahead", daemon=True)
    worker.start()
    try:
        while True:
            item, exc = q.get()
            if item is _DONE:
                if exc is not None:
                    raise exc
                return
            yield item
    finally:
        stop.set()
        while worker.is_alive():  # unblock a producer waiting on a full queue
            try:
                q.get_nowait()
            except Exception:
                pass
            worker.join(timeout=0.05)


def streamable(path: Path, options: ReadOptions | None) -> bool:
    """Whether ``path`` is read in chunks: a large CSV in the plain number format, or a large Parquet file."""
    options = options or ReadOptions()
    suffix = path.suffix.lower()
    try:
        size = path.stat().st_size
    except OSError:
        return False
    if size < STREAM_MIN_BYTES:
        return False
    if suffix in (".parquet", ".pq"):
        return True
    return suffix in (".csv", ".txt", ".tsv") and options.decimal == "." and options.thousands is None and options.header


def open_chunked(path: Path, options: ReadOptions | None = None) -> ChunkedLog:
    options = options or ReadOptions()
    name = str(path)
    suffix = path.suffix.lower()
    if suffix in (".parquet", ".pq"):
        import pyarrow as pa
        import pyarrow.parquet as pq

        from pneudiag.io.parquet_log import _metadata

        try:
            pf = pq.ParquetFile(path)
        except (pa.ArrowException, OSError) as exc:
            raise LogError(name, None, f"not a readable Parquet file ({exc})") from None
        schema = pf.schema_arrow
        metadata = _metadata(name, schema.metadata or {})
        labels = list(schema.names)
        specs, notes = resolve_columns(SourceColumns(name, labels), default_actuator(metadata, options), options.channel_map)
        return ChunkedLog(name, metadata, specs, notes, pf.metadata.num_rows, "parquet", _labels=labels)
    from pneudiag.io.csv_log import _read_head

    with open(path, "rb") as f:
        data = f.read(1 << 20)
    head = _read_head(name, data, options)
    specs, notes = resolve_columns(SourceColumns(name, head.labels, header_line=head.header_line),
                                   default_actuator(head.metadata, options), options.channel_map)
    return ChunkedLog(name, head.metadata, specs, head.notes + notes, path.stat().st_size, "csv",
                      _head_end=head.body_start, _delimiter=head.delimiter, _labels=head.labels,
                      _first_line=head.body_line)
