"""Write a log into a file as a logger does, for `pneudiag watch file:PATH`: rows appended at
--rate, the file rotated (renamed to PATH.1, a new one begun with its header) every --rotate rows.

    python benchmarks/append_file.py sample_logs/leak_chamber_p.csv /tmp/live.csv [--rate 1000] [--rotate 5000]
"""

import argparse
import os

from _replay import csv_lines, load_frames, paced

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("log")
p.add_argument("path")
p.add_argument("--rate", type=float, default=1000.0)
p.add_argument("--rotate", type=int, default=0, help="rows per file (0: never rotate)")
a = p.parse_args()
labels, rows, meta = load_frames(a.log)
head = "".join(f"# {k}: {v}\n" for k, v in meta.items()) + ",".join(labels) + "\n"
f = open(a.path, "w")
f.write(head)
written = 0
for block in paced(rows, a.rate, 10):
    f.write(csv_lines(block))
    f.flush()
    written += len(block)
    if a.rotate and written >= a.rotate:
        f.close()
        os.replace(a.path, a.path + ".1")
        f = open(a.path, "w")
        f.write(head)
        written = 0
f.close()
