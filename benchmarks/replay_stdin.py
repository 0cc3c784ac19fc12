"""Print a log as CSV on standard output at --rate samples a second, for `pneudiag watch -`.

    python benchmarks/replay_stdin.py sample_logs/valve_null_shift.csv --rate 1000 | pneudiag watch --format jsonl
"""

import argparse
import sys

from _replay import csv_lines, load_frames, paced

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("log")
p.add_argument("--rate", type=float, default=1000.0, help="samples per second (0: as fast as possible)")
a = p.parse_args()
labels, rows, meta = load_frames(a.log)
out = sys.stdout
out.write("".join(f"# {k}: {v}\n" for k, v in meta.items()) + ",".join(labels) + "\n")
for block in paced(rows, a.rate, 10):
    out.write(csv_lines(block))
    out.flush()
