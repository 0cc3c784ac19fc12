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


class SupplyDrop:
    """The supply-drop CUSUM (module docstring) fed chunk by chunk: the same result for any
    chunking. After the alarm the drop is sized over SIZE_WINDOW_S more samples, or over what
    arrived when the stream closes."""

    def __init__(self, rig_supply_pa: float, p_atm_pa: float, noise_pa: float):
        self.rig_supply = rig_supply_pa
        step = DROP_FRACTION * (rig_supply_pa - p_atm_pa)
        self.sigma = max(noise_pa, 1e-3 * step)
        self.kappa = KAPPA_SHARE * step / self.sigma
        self.g = 0.0
        self.n_ok = 0
        self.t_start: float | None = None
        self.t_alarm: float | None = None
        self.t_end: float | None = None  # where the sizing window closes
        self.window: list[np.ndarray] = []
        self.finding: Finding | None = None

    def push(self, t: np.ndarray, supply: np.ndarray) -> None:
        if self.finding is not None or not len(t):
            return
        ok = np.isfinite(supply)
        self.n_ok += int(ok.sum())
        k0 = 0
        if self.t_alarm is None:
            for k in range(len(t)):  # causal: g_k depends on samples <= k
                if not ok[k]:
                    continue
                g_new = max(0.0, self.g + (self.rig_supply - supply[k]) / self.sigma - self.kappa)
                if self.g == 0.0 and g_new > 0.0:
                    self.t_start, self.window = float(t[k]), []  # the current excursion's start: the change point
                self.g = g_new
                if self.g > 0.0:
                    self.window.append(supply[k: k + 1])
                if self.g > CUSUM_H:
                    self.t_alarm = float(t[k])
                    self.t_end = self.t_alarm + SIZE_WINDOW_S
                    k0 = k + 1
                    break
            else:
                return
        keep = (t[k0:] < self.t_end) & ok[k0:]
        self.window.append(supply[k0:][keep])
        if t[-1] >= self.t_end:
            self.close()

    def close(self) -> Finding | None:
        if self.finding is None and self.t_alarm is not None and self.n_ok >= 10:
            seg = np.concatenate(self.window)
            level = float(np.median(seg))
            size = float(self.rig_supply - level)
            evidence = [f"the logged supply pressure fell to {level / 1e3:.0f} kPa (abs) from the rig's "
                        f"{self.rig_supply / 1e3:.0f} kPa at t = {self.t_start:.2f} s; the model took the logged supply as "
                        "its input, so the valve and cylinder residuals are judged against it",
                        "a fault of the supply sensor itself would look the same: check the supply with another gauge"]
            self.finding = Finding("supply", "supply", "pressure_drop", self.t_start, self.t_alarm, size / 1e3, "kPa",
                                   0.9 if math.isfinite(size) else 0.5, evidence=evidence,
                                   details={"source": "supply_pressure channel", "cusum_threshold_sigma": CUSUM_H},
                                   residuals=["supply_pressure"])
        return self.finding


def supply_drop(t: np.ndarray, supply: np.ndarray, rig_supply_pa: float, p_atm_pa: float,
                noise_pa: float) -> Finding | None:
    """The first drop of the logged supply below the rig's by at least DROP_FRACTION of the
    gauge supply, as a Finding (onset, detection, size in kPa), or None: SupplyDrop over one chunk."""
    det = SupplyDrop(rig_supply_pa, p_atm_pa, noise_pa)
    det.push(np.asarray(t, float), np.asarray(supply, float))
    return det.close()
