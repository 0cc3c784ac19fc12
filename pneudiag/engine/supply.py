"""A logged supply pressure: the model's input, and a supply drop read off it directly.

Where a log has a ``supply_pressure`` channel, the observers take it as the supply of eq. (1)
sample by sample (engine.ekf.ekf_run_inputs), so a supply that sags while the valve and
cylinder are sound leaves their residuals healthy, as it should. A drop of the supply is
then not inferred from the chambers but read from the channel: a one-sided CUSUM, causal
(sample k uses samples <= k only, as `watch` will stream them), on the shortfall below the
rig's supply,
    g_k = max(0, g_{k-1} + (P_s,rig - P_s,k) / sigma - kappa),   alarm at g_k > h,
with kappa = KAPPA_SHARE of the smallest drop reported (DROP_FRACTION of the rig's gauge supply:
a regulator's normal wander is a few %) and h = CUSUM_H; sigma is the rig's pressure noise.
A steady shortfall below kappa sigma never accumulates; one of the full size DROP_FRACTION
adds (1 - KAPPA_SHARE) x its size per sample and alarms within a few samples.

What this cannot do: tell a fault of the supply sensor itself from a real change of the
supply. A biased or drifting supply sensor feeds a wrong input to the model, and the chambers'
residuals respond as for a supply change (filling too fast or too slow); pipeline coverage
lists the supply sensor's faults under ``cannot_detect`` for that reason.
"""

from __future__ import annotations

import math

import numpy as np

from .result import Finding

DROP_FRACTION = 0.05  # of the rig's gauge supply: the smallest drop reported (30 kPa at 6 bar)
KAPPA_SHARE = 0.8  # the CUSUM's allowance, as a share of that drop (24 kPa at 6 bar)
CUSUM_H = 50.0  # in noise standard deviations: a 30 kPa drop on 0.5 kPa noise alarms within ~5 samples
SIZE_WINDOW_S = 2.0  # the drop is sized over this long after the alarm (or to the end of the log)


def supply_drop(t: np.ndarray, supply: np.ndarray, rig_supply_pa: float, p_atm_pa: float,
                noise_pa: float) -> Finding | None:
    """The first drop of the logged supply below the rig's by at least DROP_FRACTION of the
    gauge supply, as a Finding (onset, detection, size in kPa), or None."""
    ok = np.isfinite(supply)
    if ok.sum() < 10:
        return None
    step = DROP_FRACTION * (rig_supply_pa - p_atm_pa)
    sigma = max(noise_pa, 1e-3 * step)
    kappa = KAPPA_SHARE * step / sigma
    g, start, alarm = 0.0, 0, -1
    for k in range(len(t)):  # causal: g_k depends on samples <= k
        if not ok[k]:
            continue
        g_new = max(0.0, g + (rig_supply_pa - supply[k]) / sigma - kappa)
        if g == 0.0 and g_new > 0.0:
            start = k  # where the current excursion began: the change-point estimate
        g = g_new
        if g > CUSUM_H:
            alarm = k
            break
    if alarm < 0:
        return None
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    end = min(len(t), alarm + max(1, int(SIZE_WINDOW_S / dt)))
    seg = supply[start:end][ok[start:end]]
    size = float(rig_supply_pa - np.median(seg))
    evidence = [f"the logged supply pressure fell to {np.median(seg) / 1e3:.0f} kPa (abs) from the rig's "
                f"{rig_supply_pa / 1e3:.0f} kPa at t = {t[start]:.2f} s; the model took the logged supply as its input, "
                "so the valve and cylinder residuals are judged against it",
                "a fault of the supply sensor itself would look the same: check the supply with another gauge"]
    return Finding("supply", "supply", "pressure_drop", float(t[start]), float(t[alarm]), size / 1e3, "kPa",
                   0.9 if math.isfinite(size) else 0.5, evidence=evidence,
                   details={"source": "supply_pressure channel", "cusum_threshold_sigma": CUSUM_H},
                   residuals=["supply_pressure"])
