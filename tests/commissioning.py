"""Calibrating a fitted rig again with other options, for tests that compare calibrations."""

from __future__ import annotations

from dataclasses import replace


def commissioned(fitted, logs, **calibrate_kw):
    """``fitted`` calibrated again on ``logs`` with engine.calibrate's options (opening=False, ...)."""
    from pneudiag.engine.calibrate import commission

    rig, _ = commission(logs, replace(fitted, calibration={}), **calibrate_kw)
    return rig
