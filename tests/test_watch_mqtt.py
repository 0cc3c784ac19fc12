"""`watch mqtt://`: a real Mosquitto broker (started on a free loopback port, stopped by its
pid): CSV and JSON payloads, the subscription restored after a broker restart with QoS 1,
and alarms published back with --publish-alarms."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import paho.mqtt.client as mqtt
import pytest

from pneudiag.engine.rules import load_rules
from pneudiag.io import read_log
from pneudiag.model.params import Rig
from pneudiag.stream.frames import parse_frame_option
from pneudiag.stream.runner import Collecting
from pneudiag.stream.session import Session
from pneudiag.stream.sources import Sink, parse_source

ROOT = Path(__file__).resolve().parents[1]
MOSQUITTO = shutil.which("mosquitto") or "/usr/sbin/mosquitto"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Broker:
    def __init__(self, tmp: Path):
        self.port = free_port()
        self.conf = tmp / "mosquitto.conf"
        self.conf.write_text(f"listener {self.port} 127.0.0.1\nallow_anonymous true\npersistence true\n"
                             f"persistence_location {tmp}/\n")
        self.proc = None

    def start(self):
        self.proc = subprocess.Popen([MOSQUITTO, "-c", str(self.conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 10
        while time.time() < deadline:
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.2).close()
                return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError("mosquitto did not start")

    def stop(self):
        if self.proc and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout=10)


@pytest.fixture
def broker(tmp_path):
    if not os.path.exists(MOSQUITTO):
        pytest.fail("mosquitto is not installed (.ci/run installs the Debian package)")
    b = Broker(tmp_path)
    b.start()
    yield b
    b.stop()


def publisher(port):
    c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"test-pub-{time.time_ns()}")
    c.connect("127.0.0.1", port)
    c.loop_start()
    return c


def _rows(t0, n):
    return "\n".join(f"{t0 + k * 1e-3:.4f},{100 + k * 1e-3:.4f}" for k in range(n))


def wait_for(cond, timeout=20.0):
    deadline = time.time() + timeout
    while time.time() < deadline and not cond():
        time.sleep(0.05)
    return cond()


def test_csv_and_json_payloads_and_a_broker_restart(broker):
    layout = parse_frame_option("time[s],position[mm]", {"actuator": "axis-1"})
    spec = parse_source(f"mqtt://127.0.0.1:{broker.port}/rig/samples")
    sink = Sink()
    from pneudiag.stream.mqtt_source import MqttSource

    src = MqttSource(spec, sink, layout, qos=1)
    session = Session({None: Rig()}, load_rules(), spec.text)
    runner = Collecting(session, sink, src, stale_after=60.0, exit_after_idle=None)
    th = threading.Thread(target=runner._loop, daemon=True)
    src.start()
    th.start()
    assert wait_for(lambda: any("subscribed" in m for m in runner.messages))
    pub = publisher(broker.port)
    pub.publish("rig/samples", _rows(0, 100), qos=1).wait_for_publish()
    pub.publish("rig/samples", json.dumps([{"time": 0.1 + k * 1e-3, "position": 100.0} for k in range(50)]), qos=1).wait_for_publish()
    pub.publish("rig/samples", "0.2,abc", qos=1).wait_for_publish()
    assert wait_for(lambda: session.count.rows == 150 and session.count.malformed == 1)
    pub.loop_stop()
    broker.stop()
    broker.start()  # same port: the watcher reconnects and subscribes again
    assert wait_for(lambda: any("reconnected" in m for m in runner.messages), 30)
    pub = publisher(broker.port)
    pub.publish("rig/samples", _rows(0.3, 100), qos=1).wait_for_publish()
    assert wait_for(lambda: session.count.rows == 250)
    pub.loop_stop()
    src.stop.set()
    src.close()
    sink.end()
    th.join(10)


def test_alarms_are_published_back_to_the_broker(broker, reap):
    path = ROOT / "sample_logs" / "valve_null_shift.csv"
    log = read_log(path)
    act = log.actuator()
    labels = ["time[s]"] + list(act.signals)
    frame = np.column_stack([log.time_s] + list(act.signals.values()))
    got = []
    sub = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id="test-alarms")
    sub.on_message = lambda c, u, m: got.append(json.loads(m.payload))
    sub.connect("127.0.0.1", broker.port)
    sub.subscribe("rig/alarms", qos=1)
    sub.loop_start()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "pneudiag", "watch", f"mqtt://127.0.0.1:{broker.port}/rig/samples",
                          "--frame", ",".join(labels), "--meta", "valve_null_V=5", "--meta", "actuator=axis-1",
                          "--qos", "1", "--publish-alarms", "rig/alarms", "--format", "jsonl", "--exit-after-idle", "4"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=ROOT)
    reap(p)
    pub = publisher(broker.port)
    line = p.stderr.readline().decode()  # the watcher says when it has subscribed
    assert "subscribed" in line, line
    for a in range(0, len(frame), 200):
        body = "\n".join(",".join(repr(float(x)) for x in row) for row in frame[a:a + 200])
        pub.publish("rig/samples", body, qos=1)
    out, err = p.communicate(timeout=300)
    pub.loop_stop()
    assert p.returncode == 1, err.decode()
    events = [json.loads(line) for line in out.decode().splitlines()]
    summary = events[-1]
    assert summary["event"] == "summary" and summary["samples"] == len(frame)
    assert wait_for(lambda: len(got) >= 1, 10)
    sub.loop_stop()
    assert [(a["class"], a["component"], a["kind"]) for a in got] == [("valve", "valve", "null_shift")]
    assert got[0]["event"] == "alarm" and got[0]["actuator"] == "axis-1"
