"""Slider-crank kinematics: how far the piston is below TDC at a crank angle.

The crank pin is on a circle of radius r = stroke / 2, the rod has length l; with the crank angle
theta from TDC the pin-to-crank-axis distance of the piston pin is r cos(theta) + sqrt(l^2 -
r^2 sin^2(theta)), so the drop below TDC is r + l minus that. TDC is at 0, 360 and 720 deg.
"""
from __future__ import annotations

import numpy as np

BORE_MM = 86.0
STROKE_MM = 94.6
ROD_MM = 152.0


def piston_drop_mm(crank_deg, stroke_mm: float = STROKE_MM, rod_mm: float = ROD_MM):
    """Piston distance below TDC (mm) at crank_deg (array-like); 0 at TDC, stroke_mm at BDC."""
    r = 0.5 * stroke_mm
    if not rod_mm > r > 0:
        raise ValueError(f"slider-crank needs rod_mm > stroke_mm / 2 > 0, got stroke {stroke_mm:g} mm, rod {rod_mm:g} mm")
    theta = np.radians(np.asarray(crank_deg, dtype=float))
    s = np.sin(theta)
    return r * (1.0 - np.cos(theta)) + rod_mm - np.sqrt(rod_mm * rod_mm - r * r * s * s)

