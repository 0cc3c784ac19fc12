"""Where `pneudiag watch` reads samples from. Each source runs in its own thread and hands
what it receives to a :class:`Sink` (a bounded queue the engine drains):

- ``-``: CSV lines on standard input, header first (CONTRACT.md §2)
- ``file:PATH``: a growing log followed like ``tail -F``, through rotation and truncation
- ``udp://HOST:PORT``: datagrams of whole little-endian float64 frames (``--frame``), as a
  Simulink Real-Time / xPC Target "UDP Send" block emits them
- ``tcp://HOST:PORT``: CSV lines; a client reconnecting with back-off, or with ``listen`` a
  server accepting one sender after another
- ``mqtt://HOST:PORT/TOPIC``: payloads of CSV rows in ``--frame`` order or JSON objects keyed
  by channel (pneudiag.stream.mqtt_source)
- ``opc.tcp://HOST:PORT/NODE,...``: array-valued OPC UA nodes carrying blocks of samples
  (pneudiag.stream.opcua_source, the optional extra ``pneudiag[opcua]``)

Listeners bind to 127.0.0.1 unless ``bind`` says otherwise.
"""

from __future__ import annotations

import os
import queue
import socket
import sys
import threading
import time
from dataclasses import dataclass
from urllib.parse import urlsplit

import numpy as np

from ..errors import UsageError
from .frames import CsvHeaderReader, Layout

QUEUE_ITEMS = 20_000  # items (lines-batches, datagrams) waiting for the engine before new ones are dropped


class Sink:
    """A bounded queue between a source thread and the engine; rows that do not fit are counted as dropped.

    A queue.SimpleQueue (compiled, no Python-level condition variables: a datagram a millisecond
    costs each side a few microseconds less than queue.Queue), bounded here: rows arriving while
    ``maxsize`` items wait are dropped; headers, messages and the end are never dropped."""

    def __init__(self, maxsize: int = QUEUE_ITEMS):
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.maxsize = maxsize
        self.dropped = 0
        self._lock = threading.Lock()

    def put(self, kind: str, payload=None, n: int = 0) -> None:
        item = (kind, payload, time.monotonic())
        if kind == "rows" and self.q.qsize() >= self.maxsize:
            with self._lock:
                self.dropped += n
            return
        self.q.put(item)

    def rows(self, rows: np.ndarray) -> None:
        if len(rows):
            self.put("rows", rows, len(rows))

    def header(self, layout: Layout) -> None:
        self.put("header", layout)

    def malformed(self, message: str, n: int = 1) -> None:
        self.put("malformed", (message, n))

    def info(self, message: str) -> None:
        self.put("info", message)

    def end(self, message: str | None = None) -> None:
        self.put("end", message)


@dataclass
class SourceSpec:
    kind: str  # stdin | file | udp | tcp | mqtt | opcua
    text: str
    host: str = ""
    port: int = 0
    path: str = ""
    topic: str = ""
    nodes: tuple[str, ...] = ()


def parse_source(text: str) -> SourceSpec:
    """``-``, ``file:PATH``, ``udp://HOST:PORT``, ``tcp://HOST:PORT``, ``mqtt://HOST:PORT/TOPIC``, ``opc.tcp://...``."""
    if text in ("-", ""):
        return SourceSpec("stdin", "-")
    if text.startswith("file:"):
        path = text[5:]
        if path.startswith("//"):
            path = path[2:]
        if not path:
            raise UsageError("file: needs a path, e.g. file:/var/log/rig/axis1.csv")
        return SourceSpec("file", text, path=path)
    u = urlsplit(text)
    if u.scheme in ("udp", "tcp", "mqtt", "opc.tcp"):
        try:
            port = u.port
        except ValueError:
            raise UsageError(f"{text}: bad port") from None
        if not u.hostname or port is None:
            raise UsageError(f"{text}: give a host and a port, e.g. {u.scheme}://127.0.0.1:{9000 if u.scheme != 'mqtt' else 1883}")
        if u.scheme == "mqtt":
            topic = u.path.lstrip("/")
            if not topic:
                raise UsageError(f"{text}: give the topic after the port, e.g. mqtt://127.0.0.1:1883/rig/axis-1")
            return SourceSpec("mqtt", text, u.hostname, port, topic=topic)
        if u.scheme == "opc.tcp":
            nodes = tuple(n for n in u.path.lstrip("/").split(",") if n)
            if not nodes:
                raise UsageError(f"{text}: name the node(s) after the port, e.g. opc.tcp://127.0.0.1:4840/ns=2;s=rig.samples")
            return SourceSpec("opcua", text, u.hostname, port, nodes=nodes)
        return SourceSpec(u.scheme, text, u.hostname, port)
    raise UsageError(f"unknown source '{text}': use -, file:PATH, udp://HOST:PORT, tcp://HOST:PORT, "
                     "mqtt://HOST:PORT/TOPIC or opc.tcp://HOST:PORT/NODE")


class CsvText:
    """CSV text arriving in pieces: the head (unless the layout is given), then rows."""

    def __init__(self, sink: Sink, source: str, layout: Layout | None):
        self.sink, self.source = sink, source
        self.given = layout
        self.reset()

    def reset(self) -> None:
        """A new connection or a new file: it starts with its own head."""
        self.head = None if self.given else CsvHeaderReader(self.source)
        self.layout = self.given
        self.delimiter = ","
        self.rest = b""
        if self.given is not None:
            self.sink.header(self.given)

    def feed(self, data: bytes) -> None:
        data = self.rest + data
        cut = data.rfind(b"\n")
        if cut < 0:
            self.rest = data
            return
        self.rest = data[cut + 1:]
        self.lines(data[:cut].decode("utf-8", "replace").splitlines())

    def flush(self) -> None:
        if self.rest.strip():
            self.lines([self.rest.decode("utf-8", "replace")])
        self.rest = b""

    def lines(self, lines: list[str]) -> None:
        i = 0
        if self.layout is None:
            while i < len(lines) and self.layout is None:
                try:
                    if self.head.feed(lines[i]):
                        self.layout, self.delimiter = self.head.layout, self.head.delimiter
                        self.sink.header(self.layout)
                except UsageError as exc:
                    self.sink.malformed(f"header: {exc}")
                i += 1
            lines = lines[i:]
        elif self.given is not None and lines:
            # With --frame, a header line a sender repeats (first cell not a number) is skipped.
            first = lines[0].split(",")[0].strip()
            if first and not _is_number(first) and not first.startswith("#"):
                lines = lines[1:]
        if not lines or self.layout is None:
            return
        rows, bad = self.layout.parse_csv_lines(lines, self.delimiter)
        for msg in bad:
            self.sink.malformed(msg)
        self.sink.rows(rows)


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


class Source(threading.Thread):
    def __init__(self, spec: SourceSpec, sink: Sink, layout: Layout | None):
        super().__init__(daemon=True, name=f"pneudiag-source-{spec.kind}")
        self.spec, self.sink, self.layout = spec, sink, layout
        self.stop = threading.Event()

    def close(self) -> None:
        """After the stream's last event (the loop has ended)."""

    def run(self) -> None:
        try:
            self.serve()
        except Exception as exc:  # a source that cannot go on ends the stream with its reason
            self.sink.end(f"{self.spec.text}: {exc}")


class StdinSource(Source):
    fd: int | None = None  # standard input unless set (tests feed a pipe)

    def serve(self) -> None:
        fd = sys.stdin.fileno() if self.fd is None else self.fd
        text = CsvText(self.sink, "stdin", self.layout)
        while not self.stop.is_set():
            data = os.read(fd, 1 << 16)
            if not data:
                break
            text.feed(data)
        text.flush()
        self.sink.end()


class FileSource(Source):
    """Follow a growing file like ``tail -F``: reopen it when it is replaced (rotation: another
    inode at the path) or truncated (shorter than what was read); each new file starts with its head."""

    POLL_S = 0.05

    def serve(self) -> None:
        path = self.spec.path
        text = CsvText(self.sink, path, self.layout)
        f, ino, pos = None, None, 0
        waiting_said = False
        while not self.stop.is_set():
            if f is None:
                try:
                    f = open(path, "rb")
                    ino, pos = os.fstat(f.fileno()).st_ino, 0
                except FileNotFoundError:
                    if not waiting_said:
                        self.sink.info(f"waiting for {path} to appear")
                        waiting_said = True
                    time.sleep(self.POLL_S * 4)
                    continue
            data = f.read(1 << 16)
            if data:
                pos += len(data)
                text.feed(data)
                continue
            try:
                st = os.stat(path)
            except FileNotFoundError:
                time.sleep(self.POLL_S)
                continue
            if st.st_ino != ino or st.st_size < pos:
                why = "rotated" if st.st_ino != ino else "truncated"
                rest = f.read()  # the old file's last lines, written before it was moved
                if rest and why == "rotated":
                    text.feed(rest)
                text.flush()
                f.close()
                f = None
                self.sink.info(f"{path} was {why}: reading it from its start")
                text.reset()
                continue
            time.sleep(self.POLL_S)
        if f is not None:
            f.close()


class UdpSource(Source):
    def serve(self) -> None:
        if self.layout is None:
            raise UsageError("udp:// carries no header: declare the frame with --frame \"time[s],position[m],...\"")
        self.sink.header(self.layout)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        sock.bind((self.spec.host, self.spec.port))
        sock.settimeout(0.2)
        self.sink.info(f"listening on udp://{self.spec.host}:{sock.getsockname()[1]}")
        try:
            while not self.stop.is_set():
                try:
                    data = sock.recv(65536)
                except socket.timeout:
                    continue
                rows, bad = self.layout.parse_frames(data)
                if bad:
                    self.sink.malformed(bad)
                else:
                    self.sink.rows(rows)
        finally:
            sock.close()


class TcpSource(Source):
    """CSV lines over TCP: a client reconnecting with back-off (0.5 s doubling to 8 s), or a
    server (``listen``) taking one sender after another."""

    def __init__(self, spec, sink, layout, listen: bool = False):
        super().__init__(spec, sink, layout)
        self.listen = listen

    def _read(self, conn: socket.socket, text: CsvText) -> None:
        conn.settimeout(0.2)
        while not self.stop.is_set():
            try:
                data = conn.recv(1 << 16)
            except socket.timeout:
                continue
            except OSError:
                break
            if not data:
                break
            text.feed(data)
        text.flush()

    def serve(self) -> None:
        text = CsvText(self.sink, self.spec.text, self.layout)
        if self.listen:
            srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind((self.spec.host, self.spec.port))
            srv.listen(1)
            srv.settimeout(0.2)
            self.sink.info(f"listening on tcp://{self.spec.host}:{srv.getsockname()[1]}")
            try:
                while not self.stop.is_set():
                    try:
                        conn, peer = srv.accept()
                    except socket.timeout:
                        continue
                    self.sink.info(f"sender connected from {peer[0]}:{peer[1]}")
                    with conn:
                        text.reset()
                        self._read(conn, text)
                    self.sink.info("sender disconnected")
            finally:
                srv.close()
            return
        delay = 0.5
        while not self.stop.is_set():
            try:
                conn = socket.create_connection((self.spec.host, self.spec.port), timeout=5.0)
            except OSError as exc:
                self.sink.info(f"cannot connect to {self.spec.text} ({exc.strerror or exc}); retrying in {delay:g} s")
                self.stop.wait(delay)
                delay = min(delay * 2, 8.0)
                continue
            delay = 0.5
            self.sink.info(f"connected to {self.spec.text}")
            with conn:
                text.reset()
                self._read(conn, text)
            if not self.stop.is_set():
                self.sink.info(f"{self.spec.text} closed the connection; reconnecting")


LOOPBACK = ("127.0.0.1", "localhost", "::1")


def _listen_host(spec: SourceSpec, bind: str | None) -> str:
    """Listeners bind to 127.0.0.1 unless --bind names another address (then the URL's host must agree)."""
    if bind is None:
        if spec.host not in LOOPBACK:
            raise UsageError(f"{spec.text}: a listener binds to 127.0.0.1 unless told otherwise: "
                             f"pass --bind {spec.host} to listen on {spec.host}")
        return "127.0.0.1" if spec.host == "localhost" else spec.host
    return bind


def open_source(spec: SourceSpec, sink: Sink, layout: Layout | None, *, listen: bool = False, bind: str | None = None,
                qos: int = 0) -> Source:
    if spec.kind == "stdin":
        return StdinSource(spec, sink, layout)
    if spec.kind == "file":
        return FileSource(spec, sink, layout)
    if spec.kind == "udp" or (spec.kind == "tcp" and listen):
        spec.host = _listen_host(spec, bind)
    if spec.kind == "udp":
        if layout is None:
            raise UsageError("udp:// carries no header: declare the frame with --frame \"time[s],position[m],...\"")
        return UdpSource(spec, sink, layout)
    if spec.kind == "tcp":
        return TcpSource(spec, sink, layout, listen=listen)
    if spec.kind == "mqtt":
        from .mqtt_source import MqttSource

        return MqttSource(spec, sink, layout, qos=qos)
    if spec.kind == "opcua":
        from .opcua_source import OpcuaSource

        return OpcuaSource(spec, sink, layout)
    raise UsageError(f"unknown source kind {spec.kind}")
