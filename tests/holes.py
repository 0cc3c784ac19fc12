"""The stream faults the engine's tests put into a simulated log (test_monitor, test_fastpath)."""

from __future__ import annotations

import numpy as np


def with_holes(log):
    """A 50-sample hole in time at sample 2000 (a gap), a missing pressure stretch, missing rows."""
    name, channels, t, sig = log
    keep = np.ones(len(t), bool)
    keep[2000:2050] = False
    t, sig = t[keep], {k: v[keep] for k, v in sig.items()}
    sig["pressure_n"][3000:3010] = np.nan
    for v in sig.values():
        v[3500:3505] = np.nan
    return name, channels, t, sig
