"""Send a log as CSV lines over TCP: connect to a `pneudiag watch tcp://HOST:PORT --listen`,
or (--serve) accept `pneudiag watch tcp://HOST:PORT` and send to it.

    python benchmarks/send_tcp.py sample_logs/leak_chamber_p.csv 127.0.0.1:9100 [--rate 1000] [--serve]
"""

import argparse
import socket

from _replay import csv_lines, load_frames, paced

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("log")
p.add_argument("target", help="HOST:PORT")
p.add_argument("--rate", type=float, default=1000.0, help="samples per second (0: as fast as possible)")
p.add_argument("--serve", action="store_true", help="listen on HOST:PORT and send to the watcher that connects")
a = p.parse_args()
labels, rows, meta = load_frames(a.log)
host, port = a.target.rsplit(":", 1)
if a.serve:
    srv = socket.create_server((host, int(port)))
    conn, _ = srv.accept()
else:
    conn = socket.create_connection((host, int(port)))
with conn:
    head = "".join(f"# {k}: {v}\n" for k, v in meta.items()) + ",".join(labels) + "\n"
    conn.sendall(head.encode())
    for block in paced(rows, a.rate, 10):
        conn.sendall(csv_lines(block).encode())
