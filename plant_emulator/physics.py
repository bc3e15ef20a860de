"""The actuator physics as a numba kernel: pure functions of arrays, no I/O, no randomness.

State per actuator (SI): spool position (unit), spool velocity (1/s), chamber A and B pressures (Pa),
piston position (m, 0 = valve on seat, negative = piston separated below the seat), piston
velocity (m/s), time since the valve left the seat with the gas pulse armed (s).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from plant_emulator.engine import crank_advance
from plant_emulator.params import BAR_TO_PA, ActuatorParams

# State indices.
S_SPOOL, S_SPOOL_VEL, S_PA, S_PB, S_X, S_V, S_GAS_T = range(7)
N_STATE = 7
N_DYN = 6  # the first six are integrated; S_GAS_T is a clock

# Kernel parameter indices (SI units).
(P_WN, P_ZETA, P_VFS, P_KV, P_PT, P_BETA, P_V0, P_AREA, P_MASS, P_F0, P_KSPRING, P_DAMP, P_LEAK,
 P_XLOW, P_XHIGH, P_KSTOP, P_CSTOP, P_GAS_PEAK, P_GAS_TAU) = range(19)
N_PARAM = 19

# Orifice flow turns laminar below this pressure drop (keeps the square root's slope finite).
LAMINAR_DROP_PA = 1.0e5


def kernel_params(actuator: ActuatorParams) -> np.ndarray:
    """The kernel's parameter vector for one actuator, in SI units."""
    p = np.zeros(N_PARAM)
    p[P_WN] = 2.0 * math.pi * actuator.spool_natural_hz
    p[P_ZETA] = actuator.spool_damping
    p[P_VFS] = actuator.servo_full_scale_v
    p[P_KV] = actuator.flow_coefficient
    p[P_PT] = actuator.tank_bar * BAR_TO_PA
    p[P_BETA] = actuator.bulk_modulus_pa
    p[P_V0] = actuator.dead_volume_cm3 * 1e-6
    p[P_AREA] = actuator.piston_area_mm2 * 1e-6
    p[P_MASS] = actuator.moving_mass_kg
    p[P_F0] = actuator.spring_preload_n
    p[P_KSPRING] = actuator.spring_rate_n_per_mm * 1e3
    p[P_DAMP] = actuator.viscous_damping_n_s_per_m
    p[P_LEAK] = actuator.leakage_cm3_s_per_bar * 1e-6 / BAR_TO_PA
    p[P_XLOW] = actuator.stop_low_mm * 1e-3
    p[P_XHIGH] = actuator.stop_high_mm * 1e-3
    p[P_KSTOP] = actuator.stop_stiffness_n_per_mm * 1e3
    p[P_CSTOP] = actuator.stop_damping_n_s_per_m
    p[P_GAS_PEAK] = actuator.gas_force_peak_n
    p[P_GAS_TAU] = actuator.gas_force_decay_ms * 1e-3
    return p


@numba.njit(cache=True, inline="always")
def _signed_sqrt(dp):
    # sign(dp) * sqrt(|dp|), laminar (linear) near zero.
    return dp / math.sqrt(math.sqrt(dp * dp + LAMINAR_DROP_PA * LAMINAR_DROP_PA))


@numba.njit(cache=True)
def derivatives(x, p, servo_v, supply_pa, gas_t, out):
    """Time derivative of the six dynamic states x for servo voltage servo_v; writes into out."""
    spool, spool_vel, pa, pb, pos, vel = x[0], x[1], x[2], x[3], x[4], x[5]
    wn = p[P_WN]
    spool_cmd = servo_v / p[P_VFS]
    if spool_cmd > 1.0:
        spool_cmd = 1.0
    elif spool_cmd < -1.0:
        spool_cmd = -1.0
    spool_acc = wn * wn * (spool_cmd - spool) - 2.0 * p[P_ZETA] * wn * spool_vel
    if (spool >= 1.0 and spool_acc > 0.0 and spool_vel >= 0.0) or (spool <= -1.0 and spool_acc < 0.0 and spool_vel <= 0.0):
        spool_acc = 0.0
    opening = spool
    if opening > 1.0:
        opening = 1.0
    elif opening < -1.0:
        opening = -1.0
    kv = p[P_KV]
    pt = p[P_PT]
    if opening >= 0.0:
        qa = kv * opening * _signed_sqrt(supply_pa - pa)
        qb = -kv * opening * _signed_sqrt(pb - pt)
    else:
        qa = kv * opening * _signed_sqrt(pa - pt)
        qb = -kv * opening * _signed_sqrt(supply_pa - pb)
    area = p[P_AREA]
    leak = p[P_LEAK] * (pa - pb)
    va = p[P_V0] + area * (pos - p[P_XLOW])
    vb = p[P_V0] + area * (p[P_XHIGH] - pos)
    beta = p[P_BETA]
    dpa = beta / va * (qa - area * vel - leak)
    dpb = beta / vb * (qb + area * vel + leak)
    force = area * (pa - pb) - p[P_DAMP] * vel
    if pos > 0.0:  # the piston carries the engine valve: spring and gas force act
        force -= p[P_F0] + p[P_KSPRING] * pos
        if gas_t >= 0.0:
            force -= p[P_GAS_PEAK] * math.exp(-gas_t / p[P_GAS_TAU])
    if pos < p[P_XLOW]:
        force += p[P_KSTOP] * (p[P_XLOW] - pos) - p[P_CSTOP] * vel
    elif pos > p[P_XHIGH]:
        force -= p[P_KSTOP] * (pos - p[P_XHIGH]) + p[P_CSTOP] * vel
    out[0] = spool_vel
    out[1] = spool_acc
    out[2] = dpa
    out[3] = dpb
    out[4] = vel
    out[5] = force / p[P_MASS]


@numba.njit(cache=True)
def advance(state, params, servo_v, supply_pa, gas_window_open, n_sub, dt, seat_velocity):
    """Integrate all actuators over one control tick dt with n_sub RK4 substeps.

    state[i, :] is updated in place. servo_v[i] is held over the tick (zero-order hold).
    gas_window_open says whether a seat departure in this tick starts the gas pulse (on actuators
    with a gas force).
    seat_velocity[i] is set to the piston velocity (m/s, negative) when the valve lands on its seat
    in this tick, and left untouched otherwise.
    """
    h = dt / n_sub
    k1 = np.empty(N_DYN)
    k2 = np.empty(N_DYN)
    k3 = np.empty(N_DYN)
    k4 = np.empty(N_DYN)
    tmp = np.empty(N_DYN)
    for i in range(state.shape[0]):
        x = state[i]
        p = params[i]
        u = servo_v[i]
        ps = supply_pa[i]
        for _ in range(n_sub):
            pos_before = x[S_X]
            gas_t = x[S_GAS_T]
            derivatives(x, p, u, ps, gas_t, k1)
            for j in range(N_DYN):
                tmp[j] = x[j] + 0.5 * h * k1[j]
            derivatives(tmp, p, u, ps, gas_t + 0.5 * h, k2)
            for j in range(N_DYN):
                tmp[j] = x[j] + 0.5 * h * k2[j]
            derivatives(tmp, p, u, ps, gas_t + 0.5 * h, k3)
            for j in range(N_DYN):
                tmp[j] = x[j] + h * k3[j]
            derivatives(tmp, p, u, ps, gas_t + h, k4)
            for j in range(N_DYN):
                x[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
            # Spool travel and cavitation limits.
            if x[S_SPOOL] > 1.0:
                x[S_SPOOL] = 1.0
                if x[S_SPOOL_VEL] > 0.0:
                    x[S_SPOOL_VEL] = 0.0
            elif x[S_SPOOL] < -1.0:
                x[S_SPOOL] = -1.0
                if x[S_SPOOL_VEL] < 0.0:
                    x[S_SPOOL_VEL] = 0.0
            if x[S_PA] < 0.0:
                x[S_PA] = 0.0
            if x[S_PB] < 0.0:
                x[S_PB] = 0.0
            # Gas pulse clock: starts when the valve leaves the seat while armed.
            if pos_before <= 0.0 < x[S_X]:
                x[S_GAS_T] = 0.0 if (gas_window_open and p[P_GAS_PEAK] > 0.0) else -1.0
            elif x[S_GAS_T] >= 0.0:
                x[S_GAS_T] += h
            if pos_before > 0.0 >= x[S_X]:
                seat_velocity[i] = x[S_V]


# Rows of the plant's per-tick work array work[row, valve] (the tick kernel reads and writes them).
(W_APPLIED_V, W_PENDING_V, W_COMMAND_IN_V, W_SUPPLY_PA, W_SEAT_VELOCITY, W_LVDT_MM, W_TRUE_MM, W_FULL_SCALE_V,
 W_DAC_BITS, W_NOISE_MM, W_OFFSET_MM, W_STUCK, W_STUCK_MM, W_LVDT_LO_MM, W_LVDT_HI_MM, W_ADC_BITS) = range(16)
N_WORK = 16

# crank = [angle_deg (cumulative), rpm, ripple_frac, ripple_phase_rad, gas window start, gas window end]
C_GAS_LO, C_GAS_HI = 4, 5
N_CRANK = 6


@numba.njit(cache=True)
def read_lvdt(state, noise_std_normal, work):
    """LVDT readings in mm into work[W_LVDT_MM]: true piston position + Gaussian noise + offset, or the
    stuck value; clipped to the A/D span and rounded to its step. The true position into W_TRUE_MM."""
    for i in range(state.shape[0]):
        true_mm = state[i, S_X] * 1e3
        work[W_TRUE_MM, i] = true_mm
        if work[W_STUCK, i] != 0.0:
            r = work[W_STUCK_MM, i]
        else:
            r = true_mm + work[W_NOISE_MM, i] * noise_std_normal[i] + work[W_OFFSET_MM, i]
        lo = work[W_LVDT_LO_MM, i]
        hi = work[W_LVDT_HI_MM, i]
        q = (hi - lo) / (2.0 ** work[W_ADC_BITS, i])
        if r < lo:
            r = lo
        elif r > hi - q:
            r = hi - q
        work[W_LVDT_MM, i] = lo + round((r - lo) / q) * q


@numba.njit(cache=True)
def plant_tick(state, params, work, crank, crank_sched, noise, noise_row, has_command, accept, hold_applied,
               n_sub, dt):
    """One whole plant tick, in place:
    - the new command (work[W_COMMAND_IN_V], if has_command) through the D/A: if every value is finite
      and `accept`, it becomes the pending command (applied from the next tick);
    - the actuators over dt with the command applied this tick: the pending one, or (hold_applied)
      what the caller put in work[W_APPLIED_V] (the watchdog's seating loop);
    - the crank; then the LVDT readings at the tick's end (noise[noise_row]).
    Returns whether the new command was valid (four finite numbers)."""
    n = state.shape[0]
    valid = has_command
    if has_command:
        for i in range(n):
            if not math.isfinite(work[W_COMMAND_IN_V, i]):
                valid = False
    if not hold_applied:
        for i in range(n):
            work[W_APPLIED_V, i] = work[W_PENDING_V, i]
    if valid and accept:
        for i in range(n):
            fs = work[W_FULL_SCALE_V, i]
            q = 2.0 * fs / (2.0 ** work[W_DAC_BITS, i])
            u = work[W_COMMAND_IN_V, i]
            if u > fs:
                u = fs
            elif u < -fs:
                u = -fs
            work[W_PENDING_V, i] = round(u / q) * q
    cycle_deg = crank[0] - 720.0 * math.floor(crank[0] / 720.0)
    advance(state, params, work[W_APPLIED_V], work[W_SUPPLY_PA], crank[C_GAS_LO] <= cycle_deg < crank[C_GAS_HI],
            n_sub, dt, work[W_SEAT_VELOCITY])
    crank_advance(crank, crank_sched, dt)
    read_lvdt(state, noise[noise_row], work)
    return valid
