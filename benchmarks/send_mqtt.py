"""Publish a log to an MQTT broker: CSV rows in --frame order (or --json objects), N rows a message.

    python benchmarks/send_mqtt.py sample_logs/valve_null_shift.csv 127.0.0.1:1883 rig/samples [--rate 1000] [--rows 50] [--json]

It prints the --frame to give `pneudiag watch mqtt://127.0.0.1:1883/rig/samples --frame ...`.
"""

import argparse
import json

import paho.mqtt.client as mqtt
from _replay import csv_lines, load_frames, paced

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("log")
p.add_argument("broker", help="HOST:PORT")
p.add_argument("topic")
p.add_argument("--rate", type=float, default=1000.0)
p.add_argument("--rows", type=int, default=50, help="rows per message")
p.add_argument("--json", action="store_true", help="JSON objects keyed by channel instead of CSV rows")
p.add_argument("--qos", type=int, default=1)
a = p.parse_args()
labels, rows, meta = load_frames(a.log)
print("--frame", ",".join(labels))
host, port = a.broker.rsplit(":", 1)
c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id="pneudiag-send")
c.connect(host, int(port))
c.loop_start()
keys = [lab.split("[")[0] for lab in labels]
last = None
for block in paced(rows, a.rate, a.rows):
    body = json.dumps([dict(zip(keys, map(float, r))) for r in block]) if a.json else csv_lines(block)
    last = c.publish(a.topic, body, qos=a.qos)
if last is not None:
    last.wait_for_publish()
c.loop_stop()
