"""Excitation profiles: what drives the valve (open loop) or the position loop (closed loop).

Open loop, the command in V about the valve null:
  square   the paper's validation input: +-amplitude (0.6 V) at 0.5 Hz (Figure 4)
  sine     amplitude * sin(2 pi f t)
  chirp    a linear sweep from f/10 to 10 f over the log (scipy.signal.chirp)
  leak-test  a pressure-decay test as a technician runs it: the valve drives the piston to
             its extended end stop (chamber p at supply), then the ports are blocked (after
             ``LEAK_TEST_FILL_S``) and the trapped air's pressure decays through any leak
Closed loop, the position reference in m (the platform's axes run like this):
  track       point-to-point moves between random targets over ``span`` of the stroke,
              every other move a full-span one, with dwells between
  track-sine  mid-stroke + span/2 * sin(2 pi f t)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OPEN_LOOP = ("square", "sine", "chirp", "leak-test")
LEAK_TEST_FILL_S = 2.0
CLOSED_LOOP = ("track", "track-sine")
PROFILES = OPEN_LOOP + CLOSED_LOOP


@dataclass(frozen=True)
class Drive:
    closed_loop: bool
    values: np.ndarray  # command (V) or reference (m), one per sample


def make_drive(profile: str, t: np.ndarray, *, null_v: float, stroke_m: float, amplitude_v: float,
               frequency_hz: float, span: float, phase: float, rng: np.random.Generator) -> Drive:
    """The drive of ``profile`` at times ``t``; ``phase`` (0..1 of a period) staggers platform legs."""
    w = 2 * np.pi * frequency_hz
    shift = phase / frequency_hz
    if profile == "square":
        return Drive(False, null_v + amplitude_v * np.where(np.sin(w * (t + shift)) >= 0, 1.0, -1.0))
    if profile == "sine":
        return Drive(False, null_v + amplitude_v * np.sin(w * (t + shift)))
    if profile == "leak-test":
        # Fully open towards p while filling (amplitude: the half range), then the null; the simulator blocks the ports.
        return Drive(False, np.where(t < LEAK_TEST_FILL_S, null_v + amplitude_v, null_v))
    if profile == "chirp":
        from scipy.signal import chirp  # lazily: scipy.signal costs ~1 s to import

        t1 = max(float(t[-1]), 1e-9)
        return Drive(False, null_v + amplitude_v * chirp(t, f0=frequency_hz / 10, t1=t1, f1=frequency_hz * 10, method="linear"))
    lo, hi = stroke_m * (1 - span) / 2, stroke_m * (1 + span) / 2
    if profile == "track-sine":
        return Drive(True, (lo + hi) / 2 + (hi - lo) / 2 * np.sin(w * (t + shift)))
    if profile == "track":
        return Drive(True, _point_to_point(t, lo, hi, 1.0 / frequency_hz, rng))
    raise ValueError(f"unknown profile '{profile}'")


def _point_to_point(t, lo, hi, dwell_s, rng):
    """Piecewise-constant targets, dwell drawn in [0.6, 1.4] x dwell; odd moves go end to end."""
    ref = np.empty_like(t)
    start, i, target = 0.0, 0, (lo + hi) / 2
    while start <= t[-1]:
        if i % 2:
            target = hi if target < (lo + hi) / 2 else lo
        else:
            target = rng.uniform(lo, hi)
        end = start + dwell_s * rng.uniform(0.6, 1.4)
        ref[(t >= start) & (t < end)] = target
        start, i = end, i + 1
    return ref
