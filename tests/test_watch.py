"""`pneudiag watch`: every sample log replayed through the stream sources raises exactly the
alarms `analyze` reports; the sources (stdin, file: through rotation and truncation, udp://,
tcp:// client and server); malformed input; the CLI's jsonl, report and SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pneudiag.analysis import Analyzer, expand_inputs
from pneudiag.engine.rules import load_rules
from pneudiag.io import read_log
from pneudiag.model.params import Rig
from pneudiag.stream.frames import parse_frame_option
from pneudiag.stream.runner import Collecting
from pneudiag.stream.session import Session
from pneudiag.stream.sources import FileSource, Sink, SourceSpec, StdinSource, TcpSource, UdpSource

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "sample_logs"


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _session(source="test"):
    return Session({None: Rig()}, load_rules(), source)


def _run(src, sink, session, idle=None):
    r = Collecting(session, sink, src, stale_after=60.0, exit_after_idle=idle)
    r.run()
    return r


def alarms_of(events):
    return sorted((e["actuator"], round(e["t"], 6), e["class"], e["component"], e["kind"]) for e in events if e["event"] == "alarm")


@pytest.fixture(scope="module")
def analyzed():
    """analyze's results per sample log (leak tests left out: `analyze` recognises a
    pressure-decay test from the whole record, which a stream never has)."""
    analyzer = Analyzer(Rig(), load_rules(), keep_traces=False)
    out = {}
    for path in expand_inputs([SAMPLES]):
        results = analyzer.analyze_file(path)
        if any(r.mode == "leak_test" for r in results):
            continue
        out[path] = sorted((r.actuator, round(f.detected_s, 6), f.cls, f.component, f.kind)
                           for r in results if r.status == "faulty" for f in r.faults)
    assert len(out) == 8 and sum(1 for v in out.values() if v) == 6
    return out


def _csv_bytes(path: Path) -> bytes:
    """A CSV log as it is; any other log as CSV with full-precision SI numbers."""
    if path.suffix == ".csv":
        return path.read_bytes()
    log = read_log(path)
    cols = [("time", log.time_s)]
    for a in log.actuators.values():
        cols += [(f"{a.name}.{ch}", v) for ch, v in a.signals.items()]
    lines = [",".join(c for c, _ in cols)]
    data = np.column_stack([v for _, v in cols])
    lines += [",".join(repr(float(x)) if np.isfinite(x) else "" for x in row) for row in data]
    meta = "".join(f"# {k}: {v}\n" for k, v in log.metadata.items())
    return (meta + "\n".join(lines) + "\n").encode()


def test_every_sample_log_on_stdin_raises_the_alarms_analyze_reports(analyzed):
    for path, expected in analyzed.items():
        r_fd, w_fd = os.pipe()
        data = _csv_bytes(path)

        def write():
            with os.fdopen(w_fd, "wb") as w:
                for a in range(0, len(data), 4093):  # pieces that cut lines anywhere
                    w.write(data[a:a + 4093])

        threading.Thread(target=write, daemon=True).start()
        sink = Sink()
        src = StdinSource(SourceSpec("stdin", "-"), sink, None)
        src.fd = r_fd
        session = _session()
        r = _run(src, sink, session)
        os.close(r_fd)
        assert session.count.malformed == 0 and session.count.dropped == 0
        assert alarms_of(r.events) == expected, path.name


def test_every_sample_log_as_udp_frames_raises_the_alarms_analyze_reports(analyzed):
    for path, expected in analyzed.items():
        log = read_log(path)
        labels = ["time[s]"] + [f"{a.name}.{ch}" for a in log.actuators.values() for ch in a.signals]
        layout = parse_frame_option(",".join(labels), {"valve_null_V": log.metadata.get("valve_null_V", "")})
        frames = np.column_stack([log.time_s] + [v for a in log.actuators.values() for v in a.signals.values()])
        port = free_port(socket.SOCK_DGRAM)
        sink = Sink()
        src = UdpSource(SourceSpec("udp", f"udp://127.0.0.1:{port}", "127.0.0.1", port), sink, layout)
        session = _session()
        session.warm_up()

        def send():
            time.sleep(0.3)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                for a in range(0, len(frames), 20):  # several whole frames per datagram
                    s.sendto(frames[a:a + 20].astype("<f8").tobytes(), ("127.0.0.1", port))
                    if a % 400 == 0:
                        time.sleep(0.002)

        threading.Thread(target=send, daemon=True).start()
        r = _run(src, sink, session, idle=1.5)
        assert session.count.rows == len(frames), path.name  # nothing lost
        assert alarms_of(r.events) == expected, path.name


def _rows(t0, n, dt=1e-3):
    return "".join(f"{t0 + k * dt:.4f},{100 + k * 1e-3:.4f}\n" for k in range(n))


HEADER = "# actuator: axis-1\ntime[s],position[mm]\n"


def test_file_source_follows_growth_rotation_and_truncation(tmp_path):
    path = tmp_path / "live.csv"
    path.write_text(HEADER + _rows(0, 100))
    sink = Sink()
    src = FileSource(SourceSpec("file", f"file:{path}", path=str(path)), sink, None)
    session = _session()
    done = {}

    def writer():
        time.sleep(0.4)
        with open(path, "a") as f:
            f.write(_rows(0.1, 100))  # growth
        time.sleep(0.4)
        os.rename(path, tmp_path / "live.csv.1")  # rotation: a new file with its own header
        path.write_text(HEADER + _rows(0.2, 100))
        time.sleep(0.4)
        path.write_text(HEADER + _rows(0.3, 50))  # truncation in place (shorter than what was read)
        time.sleep(0.4)
        done["ok"] = True

    threading.Thread(target=writer, daemon=True).start()
    r = _run(src, sink, session, idle=1.0)
    assert done.get("ok")
    assert session.count.rows == 350
    assert session.count.malformed == 0
    assert any("rotated" in m for m in r.messages) and any("truncated" in m for m in r.messages)
    assert session.monitors["axis-1"].out_of_order == 0


def test_malformed_lines_are_counted_and_skipped_and_the_first_shown():
    r_fd, w_fd = os.pipe()
    bad = HEADER + _rows(0, 10) + "1.0,abc\n1.1\n" + _rows(0.01, 10) + "x,y,z\n"
    os.write(w_fd, bad.encode())
    os.close(w_fd)
    sink = Sink()
    src = StdinSource(SourceSpec("stdin", "-"), sink, None)
    src.fd = r_fd
    session = _session()
    r = _run(src, sink, session)
    os.close(r_fd)
    assert session.count.rows == 20 and session.count.malformed == 3
    assert "not a number" in session.count.malformed_shown[0] and "1 fields" in session.count.malformed_shown[1]
    assert any("malformed input skipped" in m for m in r.messages)


def test_a_datagram_that_is_not_whole_frames_is_counted_as_malformed():
    layout = parse_frame_option("time[s],position[m]")
    rows, bad = layout.parse_frames(b"\x00" * 24)
    assert bad and "not a whole number" in bad and len(rows) == 0
    rows, bad = layout.parse_frames(np.arange(6, dtype="<f8").tobytes())
    assert bad is None and rows.shape == (3, 2) and rows[2, 1] == 5.0


def test_tcp_client_reconnects_and_the_server_takes_senders_one_after_another():
    # client: our test server accepts, sends half, hangs up, then sends the rest on the next connection
    port = free_port()
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", port))
    srv.listen(1)

    def serve():
        for part in (HEADER + _rows(0, 60), HEADER + _rows(0.06, 40)):
            conn, _ = srv.accept()
            conn.sendall(part.encode())
            conn.close()
        srv.close()

    threading.Thread(target=serve, daemon=True).start()
    sink = Sink()
    src = TcpSource(SourceSpec("tcp", f"tcp://127.0.0.1:{port}", "127.0.0.1", port), sink, None)
    session = _session()
    r = _run(src, sink, session, idle=2.5)
    assert session.count.rows == 100
    assert any("reconnecting" in m for m in r.messages)
    # server: two senders in turn
    port = free_port()
    sink = Sink()
    src = TcpSource(SourceSpec("tcp", f"tcp://127.0.0.1:{port}", "127.0.0.1", port), sink, None, listen=True)
    session = _session()

    def send():
        time.sleep(0.3)
        for part in (HEADER + _rows(0, 30), HEADER + _rows(0.03, 30)):
            with socket.create_connection(("127.0.0.1", port)) as c:
                c.sendall(part.encode())
            time.sleep(0.2)

    threading.Thread(target=send, daemon=True).start()
    r = _run(src, sink, session, idle=1.0)
    assert session.count.rows == 60
    assert sum("sender connected" in m for m in r.messages) == 2


def test_listeners_refuse_a_non_loopback_host_without_bind():
    from pneudiag.errors import UsageError
    from pneudiag.stream.sources import open_source, parse_source

    with pytest.raises(UsageError, match="--bind"):
        open_source(parse_source("udp://0.0.0.0:9000"), Sink(), parse_frame_option("time[s],position[m]"))


def _cli(*args, stdin=None, **kw):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "pneudiag", "watch", *map(str, args)], stdin=stdin,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=ROOT, **kw)


def test_cli_stdin_jsonl_alarm_summary_report_and_exit_code(tmp_path, reap):
    report = tmp_path / "watch.json"
    with open(SAMPLES / "valve_null_shift.csv", "rb") as f:
        p = _cli("--format", "jsonl", "--report", report, stdin=f)
        reap(p)
        out, err = p.communicate(timeout=300)
    assert p.returncode == 1, err
    lines = [json.loads(line) for line in out.decode().splitlines()]
    alarms = [e for e in lines if e["event"] == "alarm"]
    assert [(a["class"], a["component"], a["kind"]) for a in alarms] == [("valve", "valve", "null_shift")]
    assert alarms[0]["t"] == alarms[0]["detected_s"] and alarms[0]["actuator"] == "axis-1"
    assert lines[-1]["event"] == "summary" and lines[-1]["interrupted"] is False
    doc = json.loads(report.read_text())
    assert doc["schema"] == "pneudiag.report/1" and doc["results"][0]["status"] == "faulty"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_cli_signal_writes_summary_and_report_and_exits_130(tmp_path, sig, reap):
    """Also when the process inherits SIGINT ignored, as `cmd &` in a script (no job control)
    starts it: watch installs its own handler."""
    port = free_port()
    report = tmp_path / "r.md"
    p = _cli("tcp://127.0.0.1:%d" % port, "--listen", "--format", "jsonl", "--report", report,
             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    reap(p)
    deadline = time.time() + 60
    while time.time() < deadline:  # wait for the listener
        try:
            c = socket.create_connection(("127.0.0.1", port), timeout=0.5)
            break
        except OSError:
            time.sleep(0.2)
    with c:
        c.sendall((HEADER + _rows(0, 2000)).encode())
    time.sleep(2.0)
    p.send_signal(sig)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    summary = json.loads(out.decode().splitlines()[-1])
    assert summary["event"] == "summary" and summary["interrupted"] is True and summary["samples"] == 2000
    assert report.read_text().startswith("# pneudiag report")


def test_the_dashboard_shows_each_actuators_state_rate_and_a_stale_warning():
    from io import StringIO

    from rich.console import Console

    from pneudiag.stream.dashboard import MAX_REFRESH_HZ, Dashboard

    session = _session("udp://127.0.0.1:9")
    session.set_layout(parse_frame_option("time[s],axis-1.position[mm],axis-2.position[mm]"))
    t = np.arange(2000) * 1e-3
    session.feed(np.column_stack([t, 100 + t, 50 + t]), [time.monotonic()])
    session.count.last_arrival = time.monotonic() - 10.0  # nothing for 10 s
    dash = Dashboard(session.source, stale_after=5.0)
    buf = StringIO()
    Console(file=buf, width=160, force_terminal=False).print(dash.render(session, ["a note"]))
    out = buf.getvalue()
    assert "axis-1" in out and "axis-2" in out and "healthy" in out
    assert "STALE: no data for 10 s" in out and "samples 2,000" in out and "a note" in out
    assert dash.due() and not dash.due()  # at most MAX_REFRESH_HZ frames a second
    assert MAX_REFRESH_HZ <= 10


def test_rows_waiting_in_the_queue_are_processed_before_the_idle_exit():
    """--exit-after-idle counts from the last arrival, but rows that arrived in time and still wait
    (the loop was held by an isolation, or here takes one queue item at a time) are not lost."""
    log = read_log(SAMPLES / "healthy_track.csv")
    act = next(iter(log.actuators.values()))
    layout = parse_frame_option(",".join(["time[s]"] + list(act.signals)),
                                {"valve_null_V": log.metadata.get("valve_null_V", "")})
    frames = np.column_stack([log.time_s] + list(act.signals.values()))[:2000]
    sink = Sink()
    sink.header(layout)
    for a in range(0, len(frames), 100):
        sink.rows(frames[a:a + 100])
    time.sleep(0.3)  # every row arrived 0.3 s ago: idle from the start

    class Queued:  # the rows are already in the sink's queue, as a source thread leaves them
        stop = threading.Event()

        def start(self):
            pass

        def close(self):
            pass

    session = _session()
    r = Collecting(session, sink, Queued(), stale_after=60.0, exit_after_idle=0.1)
    r.DRAIN = 1
    r.run()
    assert session.count.rows == len(frames)
