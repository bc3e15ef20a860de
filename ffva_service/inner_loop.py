"""Closing the controller's inner position loop around a sampled actuator model: the design model's
G(z) from the loop's reference to the LVDT. The emulator's linearisation (plant_emulator/linear_model.py)
and identification (identification.py) both close it here."""
from __future__ import annotations

import numpy as np
from scipy import signal


def close_inner_loop(ad: np.ndarray, bd: np.ndarray, c: np.ndarray, *, inner_loop_gain_v_per_mm: float,
                     command_delay_ticks: int) -> tuple[int, tuple[float, ...], tuple[float, ...]]:
    """(delay_ticks, a, b) of G(z) for an actuator sampled at the tick rate, x(k+1) = ad x(k) + bd u(k),
    y(k) = c x(k) (u: servo volts, y: LVDT mm), with the inner loop command(k) = kp (r(k) - y(k))
    reaching the actuator command_delay_ticks ticks later."""
    ad = np.asarray(ad, dtype=float)
    bd = np.asarray(bd, dtype=float).reshape(-1)
    c = np.asarray(c, dtype=float).reshape(-1)
    n = ad.shape[0]
    kp = inner_loop_gain_v_per_mm
    dly = command_delay_ticks
    # z = [x; the last dly commands, the newest first]
    size = n + dly
    a_cl = np.zeros((size, size))
    a_cl[:n, :n] = ad
    b_cl = np.zeros((size, 1))
    if dly == 0:  # the command acts over the tick of its own sample
        a_cl[:n, :n] -= kp * np.outer(bd, c)
        b_cl[:n, 0] = kp * bd
    else:
        a_cl[:n, n + dly - 1] = bd
        for j in range(1, dly):
            a_cl[n + j, n + j - 1] = 1.0
        a_cl[n, :n] = -kp * c
        b_cl[n, 0] = kp
    c_cl = np.zeros((1, size))
    c_cl[0, :n] = c
    num, den = signal.ss2tf(a_cl, b_cl, c_cl, np.zeros((1, 1)))
    num = np.asarray(num[0], dtype=float) / den[0]
    den = np.asarray(den, dtype=float) / den[0]
    # In z^-1 form the numerator's leading zeros (in powers of z) are the delay.
    scale = np.max(np.abs(num))
    lead = 0
    while lead < len(num) - 1 and abs(num[lead]) <= 1e-9 * scale:
        lead += 1
    return lead, tuple(den), tuple(num[lead:])
