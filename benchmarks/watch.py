"""`pneudiag watch`: replay speed on standard input, and six actuators at 1 kHz over UDP.

    python benchmarks/watch.py [--seconds 20] [--replay-seconds 60] [--frames 1] [--no-engine]

1. stdin: a healthy closed-loop log of one actuator (seed rig, 1 kHz, five channels) as CSV
   bytes through a pipe into the stdin source, the session and the runner of `watch`
   (in this process, kernels loaded first); samples/s from the first byte to the summary.
2. six actuators at 1 kHz: a simulated six-axis platform (healthy) sent by
   benchmarks/send_udp.py from another process, one 31-value float64 frame per datagram at
   1000 frames/s (``--frames N``: N frames per datagram, 1000/N datagrams/s), received by the
   udp:// source of `watch` in this process. Reported: the
   CPU time this process used (all its threads) per second of stream, as % of one core,
   and the latency from a datagram's arrival (the source thread's timestamp) to the end of
   the engine's decision on it: p50 / p99 / max; and the CPU time of each thread while the
   sender ran (Linux /proc/self/task: user + system, 10 ms ticks): the source thread
   (receive, decode, queue), the runner's (drain, split, the engine), the rest.
   ``--no-engine``: the same with Session.feed only counting the rows and the latency (no
   engine at all): what the source thread, the queue and the runner loop cost by themselves.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pneudiag.engine.rules import load_rules  # noqa: E402
from pneudiag.io import write_log  # noqa: E402
from pneudiag.model.params import Rig  # noqa: E402
from pneudiag.sim.simulate import SimConfig, simulate  # noqa: E402
from pneudiag.stream.frames import parse_frame_option  # noqa: E402
from pneudiag.stream.runner import Collecting  # noqa: E402
from pneudiag.stream.session import Session  # noqa: E402
from pneudiag.stream.sources import Sink, SourceSpec, StdinSource, UdpSource  # noqa: E402


def stdin_replay(seconds: float) -> str:
    log, _ = simulate(Rig(), SimConfig(profile="track", duration_s=seconds, seed=5))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "replay.csv"
        write_log(log, path)
        data = path.read_bytes()
    session = Session({None: Rig()}, load_rules(), "-")
    session.warm_up()
    r_fd, w_fd = os.pipe()

    def write():
        with os.fdopen(w_fd, "wb") as w:
            w.write(data)

    sink = Sink()
    src = StdinSource(SourceSpec("stdin", "-"), sink, None)
    src.fd = r_fd
    runner = Collecting(session, sink, src, stale_after=60.0)
    t0 = time.perf_counter()
    threading.Thread(target=write, daemon=True).start()
    runner.run()
    wall = time.perf_counter() - t0
    os.close(r_fd)
    n = session.count.rows
    alarms = sum(e["event"] == "alarm" for e in runner.events)
    return f"stdin replay, one actuator: {n:,} samples in {wall:.2f} s = {n / wall:,.0f} samples/s ({alarms} alarms)"


def _thread_cpu() -> dict[int, tuple[float, float]]:
    """CPU seconds (user, system) of each live thread of this process, by its native id (Linux)."""
    out: dict[int, tuple[float, float]] = {}
    tick = os.sysconf("SC_CLK_TCK")
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tasks:
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        out[int(tid)] = (int(fields[11]) / tick, int(fields[12]) / tick)
    return out


def _count_only(self, rows, arrivals=None):
    """Session.feed without the engine (--no-engine): counts and latencies only."""
    self.count.rows += len(rows)
    now = time.monotonic()
    if arrivals:
        self.count.lag_s = now - arrivals[0]
        self.count.latencies.extend(now - a for a in arrivals)
    return []


def six_axes(seconds: float, frames: int = 1) -> str:
    log, _ = simulate(Rig(), SimConfig(profile="track", duration_s=seconds + 1.0, seed=9, actuators=6))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "platform.parquet"
        write_log(log, path)
        labels = ["time[s]"] + [f"{a.name}.{ch}" for a in log.actuators.values() for ch in a.signals]
        layout = parse_frame_option(",".join(labels), {"valve_null_V": log.metadata.get("valve_null_V", "")})
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        session = Session({None: Rig()}, load_rules(), f"udp://127.0.0.1:{port}")
        session.warm_up()
        sink = Sink()
        src = UdpSource(SourceSpec("udp", session.source, "127.0.0.1", port), sink, layout)
        runner = Collecting(session, sink, src, stale_after=60.0, exit_after_idle=1.0)
        th = threading.Thread(target=runner.run, name="pneudiag-runner")
        th.start()
        time.sleep(0.5)
        cpu0, wall0 = time.process_time(), time.perf_counter()
        threads0 = _thread_cpu()
        sender = subprocess.Popen([sys.executable, str(ROOT / "benchmarks" / "send_udp.py"), str(path),
                                   f"127.0.0.1:{port}", "--rate", "1000", "--frames", str(frames)],
                                  stdout=subprocess.DEVNULL, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        sender.wait()
        wall_send = time.perf_counter() - wall0
        threads1 = _thread_cpu()
        src_id, runner_id = src.native_id, th.native_id
        th.join()
        cpu = time.process_time() - cpu0
        wall = time.perf_counter() - wall0
    lat = session.latency_ms()
    n = session.count.rows
    stream_s = n / 1000.0
    kind = lambda k: "source" if k == src_id else "runner" if k == runner_id else "other"  # noqa: E731
    split: dict[str, list[float]] = {}
    for k, (user, system) in threads1.items():
        u0, s0 = threads0.get(k, (0.0, 0.0))
        acc = split.setdefault(kind(k), [0.0, 0.0])
        acc[0] += user - u0
        acc[1] += system - s0
    threads = ", ".join(f"{k} {100 * (u + s_) / wall_send:.1f} % (user {100 * u / wall_send:.1f}, system "
                        f"{100 * s_ / wall_send:.1f})" for k, (u, s_) in sorted(split.items()))
    return (f"six actuators at 1 kHz over UDP: {n:,} frames of {len(labels)} values received "
            f"(dropped {session.count.dropped}, sent over {wall_send:.1f} s); CPU {100 * cpu / stream_s:.1f} % of one core "
            f"per second of stream ({cpu:.1f} s over {wall:.1f} s wall, the sender's start-up and 1 s idle exit included); "
            f"latency arrival -> decision p50 {lat.get('p50')} ms, p99 {lat.get('p99')} ms, max {lat.get('max')} ms; "
            f"threads while sending, % of one core: {threads}; "
            f"{sum(e['event'] == 'alarm' for e in runner.events)} alarms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="length of the six-axis stream")
    ap.add_argument("--replay-seconds", type=float, default=60.0, help="length of the log replayed on stdin")
    ap.add_argument("--frames", type=int, default=1, help="frames per datagram of the six-axis stream")
    ap.add_argument("--no-engine", action="store_true", help="the six-axis stream only, Session.feed only counting")
    a = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    if a.no_engine:
        Session.feed = _count_only
    else:
        print(stdin_replay(a.replay_seconds), flush=True)
    print(six_axes(a.seconds, a.frames), flush=True)


if __name__ == "__main__":
    main()
