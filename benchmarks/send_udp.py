"""Send a log as UDP datagrams of little-endian float64 frames, as a Simulink Real-Time
"UDP Send" block does (one frame per sample, or several per datagram).

    python benchmarks/send_udp.py sample_logs/valve_null_shift.csv 127.0.0.1:9000 [--rate 1000] [--frames 1]

It prints the --frame to give `pneudiag watch udp://127.0.0.1:9000 --frame ...` first.
"""

import argparse
import socket

from _replay import load_frames, paced

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("log")
p.add_argument("target", help="HOST:PORT")
p.add_argument("--rate", type=float, default=1000.0, help="samples per second (0: as fast as possible)")
p.add_argument("--frames", type=int, default=1, help="frames per datagram")
a = p.parse_args()
labels, rows, meta = load_frames(a.log)
print("--frame", ",".join(labels))
host, port = a.target.rsplit(":", 1)
with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
    for block in paced(rows, a.rate, a.frames):
        s.sendto(block.astype("<f8").tobytes(), (host, int(port)))
