"""The per-tick arithmetic of the switched repetitive / PID law, as one numba kernel.

The kernel owns nothing: all state lives in arrays that KernelState (below) allocates and offers to
ffva_service.controller through named reads and writes; the kernel gets them plain. One call per tick
does, for all four valves: crank tracking (unwrap and an alpha-beta speed estimate), the segment / dwell
state machine with its angle triggers, the repetitive correction played back on ramp segments, the dwell
PI(D) with persistent integrators and bumpless hand-offs, the inner proportional loop, fault checks and
the per-cycle figures. Whatever needs a decision (a segment ended, a cycle ended, a trigger was missed)
is returned as flag bits and handled in Python between ticks.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

# ---- valve modes
MODE_SEAT, MODE_OPENING, MODE_LIFT, MODE_CLOSING = 0, 1, 2, 3
MODE_NAMES = ("seat", "opening", "lift", "closing")

# ---- returned flags
FLAG_SEGMENT_DONE = 1 << 0  # per valve: see iv[:, I_DONE] (DONE_* bits)
FLAG_CYCLE_DONE = 1 << 1  # the crank passed 720 deg: figures of the last cycle are in the done slots
FLAG_MISSED = 1 << 2  # a valve could not start its opening segment in time (iv[:, I_MISSED])
FLAG_RESYNC = 1 << 3  # the crank jumped: the tracker restarted from the measured angle
FLAG_TRACKER_READY = 1 << 4  # the speed estimate became valid this tick
FLAG_SPEED = 1 << 5  # the speed fault was raised or cleared this tick (KernelState.speed_fault: which)

# ---- the speed fault (g[G_SPEED_FAULT]): the tracked speed outside the rig's range seats every valve
SPEED_IN_RANGE, SPEED_OVER, SPEED_UNDER = 0, 1, 2

# ---- iv[:, I_DONE] bits: what happened to the valve this tick
DONE_OPENED = 1 << 0  # the opening segment ended: the lift dwell begins (prepare the closing segment)
DONE_SEATED = 1 << 1  # the closing segment ended: the seat dwell begins (arm the next event)
DONE_OPEN_RECORDED = 1 << 2  # the opening's error record (segment plus tail) is complete: learn it
DONE_CLOSE_RECORDED = 1 << 3  # likewise for the closing

# ---- per-valve fault bits (iv[:, I_FAULTS])
VFAULT_LVDT_RANGE = 1 << 0
VFAULT_LVDT_STUCK = 1 << 1
VFAULT_PISTON_ENVELOPE = 1 << 2
VFAULT_SATURATION = 1 << 3  # set by the controller after a segment saturated for its whole ramp
CONTROLLER_FAULT_BITS = 8  # the fault word: the controller's own faults in bits 0-7, then 4 bits per valve


@numba.njit(cache=True)
def valve_fault_shift(v):
    return CONTROLLER_FAULT_BITS + 4 * v


VFAULT_NAMES = {VFAULT_LVDT_RANGE: "lvdt_out_of_range", VFAULT_LVDT_STUCK: "lvdt_stuck",
                VFAULT_PISTON_ENVELOPE: "lift_above_piston_envelope", VFAULT_SATURATION: "command_saturated"}

# ---- globals g[]
(G_DT, G_THETA_UNWRAP, G_LAST_CRANK, G_THETA_HAT, G_OMEGA_HAT, G_ALPHA, G_BETA, G_READY, G_INIT_TICKS,
 G_INIT_THETA0, G_CYCLE, G_KP_INNER, G_SERVO_LIMIT, G_PID_KP, G_PID_KI, G_PID_KD, G_FROZEN, G_PRE_S,
 G_THR_MM, G_SEAT_THR_MM, G_LVDT_LO, G_LVDT_HI, G_STUCK_TICKS, G_STUCK_MOVE_MM, G_ENVELOPE_TOL_MM,
 G_MAX_DEG_PER_TICK, G_CYCLE_TICKS, G_DONE_CYCLE_TICKS, G_DONE_CYCLE, G_ENVELOPE_STEP_DEG, G_SEAT_LEVEL,
 G_RETRACT_V, G_PREDICT) = range(33)
N_G = 33
# the crank's travel and time in the cycle running and the one just completed; the speed range: trip
# outside (lo, hi) deg/s, clear inside (lo, hi), after a run of confirm ticks either way
(G_CYCLE_TRAVEL, G_CYCLE_TIME, G_DONE_CYCLE_TRAVEL, G_DONE_CYCLE_TIME, G_SPEED_TRIP_LO, G_SPEED_TRIP_HI,
 G_SPEED_CLEAR_LO, G_SPEED_CLEAR_HI, G_SPEED_CONFIRM, G_SPEED_COUNT, G_SPEED_FAULT) = range(N_G, N_G + 11)
N_G += 11
# G_PREDICT > 0: the tick runs on copies to predict the command of a coming tick (predict_commands): the
# LVDT input is ignored and each valve's lift is predicted from its desired lift and its last error
# times G_PREDICT (the error's decay a tick); faults and error records are left as they are.
# A valve whose LVDT cannot be trusted (out of range, stuck) or reads above the piston envelope is
# driven to its seat at -G_RETRACT_V (about 0.5 m/s at 1 V) or faster if the seat regulator asks for
# more: its segment is dropped and it rests in the seat dwell, disarmed, until the fault clears; the
# cycle boundary re-arms it. A fault that clears while the reading has not moved since (a stuck LVDT
# whose valve now rests: commanded to stay, it is not stuck) leaves the valve held the same way, its
# integrators frozen, without a fault (I_SEAT_HOLD): the loop around a frozen reading is open, and the
# seat regulator would drive the actuator wherever its integrator took it. The hold ends when the
# reading moves or the valve's next opening starts (the retry: a stuck LVDT raises the fault again as
# soon as the desired lift has moved G_STUCK_MOVE_MM).
# A speed fault (G_SPEED_FAULT) seats every valve likewise, its LVDT trusted: the seat regulator
# holds it at the seat level, its integrator frozen.
VFAULT_SEAT_NOW = VFAULT_LVDT_RANGE | VFAULT_LVDT_STUCK | VFAULT_PISTON_ENVELOPE

# ---- per-valve floats fv[v, :]
(V_DESIRED, V_T0, V_PHI, V_I_SEAT, V_I_LIFT, V_SEG_FROM, V_SEG_TO, V_SEG_I_FROM, V_SEG_I_TO, V_LIFT, V_OPEN_ABS,
 V_CLOSE_ABS, V_RAMP_S, V_THR_T_OPEN, V_THR_T_CLOSE, V_ACTIVE_OPEN_ABS, V_ACTIVE_CLOSE_ABS, V_PREV_E,
 V_PREV_Y, V_Y_HIST0, V_Y_HIST1, V_Y_HIST2, V_Y_HIST3, V_PREV_THETA,
 # figures of the cycle running
 V_M_MAXERR, V_M_SUMSQ, V_M_PEAK, V_M_OPEN_ERR, V_M_CLOSE_ERR, V_M_SEAT_VEL,
 # figures of the cycle just completed
 V_D_MAXERR, V_D_SUMSQ, V_D_PEAK, V_D_OPEN_ERR, V_D_CLOSE_ERR, V_D_SEAT_VEL) = range(36)
N_FV = 36
# fv[v, V_STUCK_RING:V_STUCK_RING + stuck_ticks]: the desired lifts the readings of the last stuck_ticks
# ticks answered, a ring indexed by I_STUCK_COUNT (KernelState.configure sizes it)
V_STUCK_RING = N_FV

# ---- per-valve ints iv[v, :]
(I_MODE, I_J, I_ARMED, I_DONE, I_MISSED, I_SAT_COUNT, I_STUCK_COUNT, I_FAULTS, I_M_N,
 I_D_N, I_SEG_N0, I_SEG_N1, I_REC_J0, I_REC_J1, I_REC_END0, I_REC_END1, I_TAIL, I_SEAT_HOLD) = range(18)
N_IV = 18

NAN = math.nan
# ticks of crank history kept for predictions (a power of two): a cycle and a quarter at 10 kHz down to 92 rpm
CRANK_HISTORY_TICKS = 1 << 14
# a prediction's first ticks go at the tracked speed, blended into the history's over this many ticks:
# one cycle's history carries two encoder quantisations, the tracked speed only one, and its error grows
# with the square of the reach (at 10 kHz and 1000 rpm the blend kept a played entry of 20 ticks within
# 0.038 V of the command that came, where the history alone gave 0.051 V and the speed alone 0.036 V;
# of 50 ticks 0.076 V, against 0.10 and 0.13 V)
BLEND_TICKS = 50.0


@numba.njit(cache=True)
def _record_max_abs(current, value):
    if math.isnan(current) or abs(value) > abs(current):
        return value
    return current


@numba.njit(cache=True, inline="always")
def _at(buf, v, k, n, x):
    """buf[v, k, x] for a fractional index x, linear in between, held at both ends."""
    if x <= 0.0:
        return buf[v, k, 0]
    i0 = int(x)
    if i0 >= n - 1:
        return buf[v, k, n - 1]
    f = x - i0
    return buf[v, k, i0] * (1.0 - f) + buf[v, k, i0 + 1] * f


@numba.njit(cache=True)
def control_tick(g, fv, iv, seg_p, seg_corr, seg_err, envelope_mm, lvdt_mm, crank_deg, servo_out, desired_out, tick_out):
    """One control tick for every valve. Returns FLAG_* bits; tick_out gets [valve fault bits, 4 bits a
    valve from bit CONTROLLER_FAULT_BITS (8) on; the cycle; the four valve modes]. Never raises on finite inputs; a
    non-finite LVDT reading counts as out of range and its valve is held (zero servo command)."""
    flags = 0
    dt = g[G_DT]
    n_valves = fv.shape[0]

    # ------------------------------------------------------------------ crank tracking
    d = crank_deg - g[G_LAST_CRANK]
    if d < -360.0:
        d += 720.0
    elif d > 360.0:
        d -= 720.0
    g[G_LAST_CRANK] = crank_deg
    if d < -0.5 or d > g[G_MAX_DEG_PER_TICK]:
        # The crank jumped (plant restart, lost samples): tracking restarts from the measured angle. The
        # cycle counter counts measured crank travel only, 720 deg a cycle, and a resync adds none: a jump
        # forward counts as the travel it measured (less than 360 deg), a jump back stays in the cycle
        # running at the measured angle (cycle numbers only ever increase).
        flags |= FLAG_RESYNC
        if d > 0.0:
            g[G_THETA_UNWRAP] += d
        else:
            g[G_THETA_UNWRAP] = math.floor(g[G_THETA_UNWRAP] / 720.0) * 720.0 + crank_deg
            d = 0.0
        g[G_READY] = 0.0
        g[G_INIT_TICKS] = 0.0
        g[G_INIT_THETA0] = g[G_THETA_UNWRAP]
        g[G_THETA_HAT] = g[G_THETA_UNWRAP]
    else:
        g[G_THETA_UNWRAP] += d
    theta = g[G_THETA_UNWRAP]
    if g[G_READY] == 0.0:
        g[G_INIT_TICKS] += 1.0
        if g[G_INIT_TICKS] == 1.0:
            g[G_INIT_THETA0] = theta
        g[G_THETA_HAT] = theta
        if g[G_INIT_TICKS] >= 20.0:
            g[G_OMEGA_HAT] = (theta - g[G_INIT_THETA0]) / ((g[G_INIT_TICKS] - 1.0) * dt)
            if g[G_OMEGA_HAT] > 0.0:
                g[G_READY] = 1.0
                flags |= FLAG_TRACKER_READY
    else:
        pred = g[G_THETA_HAT] + g[G_OMEGA_HAT] * dt
        r = theta - pred
        g[G_THETA_HAT] = pred + g[G_ALPHA] * r
        g[G_OMEGA_HAT] += g[G_BETA] * r / dt
    theta_hat = g[G_THETA_HAT]
    omega = g[G_OMEGA_HAT]
    ready = g[G_READY] == 1.0 and omega > 0.0

    # ------------------------------------------------------------------ the rig's speed range
    # Tripped when the tracked speed stays outside the trip band for G_SPEED_CONFIRM ticks, cleared
    # when it stays inside the clear band as long; held while the tracker re-acquires.
    fault_now = g[G_SPEED_FAULT]
    if ready:
        if omega > g[G_SPEED_TRIP_HI]:
            seen = float(SPEED_OVER)
        elif omega < g[G_SPEED_TRIP_LO]:
            seen = float(SPEED_UNDER)
        elif fault_now != SPEED_IN_RANGE and not g[G_SPEED_CLEAR_LO] <= omega <= g[G_SPEED_CLEAR_HI]:
            seen = fault_now
        else:
            seen = float(SPEED_IN_RANGE)
        if seen != fault_now:
            g[G_SPEED_COUNT] += 1.0
            if g[G_SPEED_COUNT] >= g[G_SPEED_CONFIRM]:
                g[G_SPEED_FAULT] = seen
                g[G_SPEED_COUNT] = 0.0
                flags |= FLAG_SPEED
        else:
            g[G_SPEED_COUNT] = 0.0
    else:
        g[G_SPEED_COUNT] = 0.0
    seat_all = g[G_SPEED_FAULT] != SPEED_IN_RANGE

    # ------------------------------------------------------------------ cycle bookkeeping
    cycle = math.floor(theta / 720.0) + 1.0
    if cycle != g[G_CYCLE]:
        if g[G_CYCLE] > 0.0:
            flags |= FLAG_CYCLE_DONE
            g[G_DONE_CYCLE] = g[G_CYCLE]
            g[G_DONE_CYCLE_TICKS] = g[G_CYCLE_TICKS]
            g[G_DONE_CYCLE_TRAVEL] = g[G_CYCLE_TRAVEL]
            g[G_DONE_CYCLE_TIME] = g[G_CYCLE_TIME]
            for v in range(n_valves):
                fv[v, V_D_MAXERR] = fv[v, V_M_MAXERR]
                fv[v, V_D_SUMSQ] = fv[v, V_M_SUMSQ]
                fv[v, V_D_PEAK] = fv[v, V_M_PEAK]
                fv[v, V_D_OPEN_ERR] = fv[v, V_M_OPEN_ERR]
                fv[v, V_D_CLOSE_ERR] = fv[v, V_M_CLOSE_ERR]
                fv[v, V_D_SEAT_VEL] = fv[v, V_M_SEAT_VEL]
                iv[v, I_D_N] = iv[v, I_M_N]
                fv[v, V_M_MAXERR] = 0.0
                fv[v, V_M_SUMSQ] = 0.0
                fv[v, V_M_PEAK] = -1e9
                fv[v, V_M_OPEN_ERR] = NAN
                fv[v, V_M_CLOSE_ERR] = NAN
                fv[v, V_M_SEAT_VEL] = NAN
                iv[v, I_M_N] = 0
        g[G_CYCLE] = cycle
        g[G_CYCLE_TICKS] = 0.0
        g[G_CYCLE_TRAVEL] = 0.0
        g[G_CYCLE_TIME] = 0.0
    g[G_CYCLE_TICKS] += 1.0
    g[G_CYCLE_TRAVEL] += d
    g[G_CYCLE_TIME] += dt

    frozen = g[G_FROZEN] != 0.0
    kp_inner = g[G_KP_INNER]
    limit = g[G_SERVO_LIMIT]
    pre_s = g[G_PRE_S]
    seat = g[G_SEAT_LEVEL]
    env_idx = int((theta_hat - 720.0 * math.floor(theta_hat / 720.0)) / g[G_ENVELOPE_STEP_DEG])
    if env_idx >= envelope_mm.shape[1]:
        env_idx = envelope_mm.shape[1] - 1

    predict = g[G_PREDICT] != 0.0
    for v in range(n_valves):
        y = lvdt_mm[v]
        mode = iv[v, I_MODE]
        iv[v, I_DONE] = 0
        iv[v, I_MISSED] = 0
        if predict:
            faults = iv[v, I_FAULTS]
        elif not math.isfinite(y):
            iv[v, I_FAULTS] |= VFAULT_LVDT_RANGE
            iv[v, I_MODE] = MODE_SEAT
            iv[v, I_ARMED] = 0
            iv[v, I_SEAT_HOLD] = 1
            fv[v, V_DESIRED] = seat
            servo_out[v] = -g[G_RETRACT_V]
            desired_out[v] = seat
            continue
        else:
            # ---- faults seen in the measurement
            faults = iv[v, I_FAULTS] & VFAULT_SATURATION
            if y <= g[G_LVDT_LO] or y >= g[G_LVDT_HI]:
                faults |= VFAULT_LVDT_RANGE
            # Stuck: the reading has not changed for the last stuck_ticks ticks while the desired lift
            # those readings answered (the last tick's) moved by more than G_STUCK_MOVE_MM within the
            # same ticks. A still reading of a valve commanded to stay is not stuck, so the fault clears
            # stuck_ticks ticks after its reaction has seated the valve. The window's desired lifts are
            # kept in a ring (one slot a tick of the frozen run) and scanned only while the reading has
            # been frozen that long: exact, and at most stuck_ticks compares a valve (20: the tick's
            # median stayed at 2.0-2.1 us on a noise-free plant, whose seated valves' readings stay
            # frozen). A running min / max would need the window's values anyway, to drop the one
            # leaving it.
            n_stuck = int(g[G_STUCK_TICKS])
            if y == fv[v, V_PREV_Y]:
                iv[v, I_STUCK_COUNT] += 1
            else:
                iv[v, I_STUCK_COUNT] = 0
                iv[v, I_SEAT_HOLD] = 0  # the reading moves: nothing to hold the valve for
            frozen_ticks = iv[v, I_STUCK_COUNT]
            fv[v, V_STUCK_RING + frozen_ticks % n_stuck] = fv[v, V_DESIRED]
            if frozen_ticks >= n_stuck:
                lo = fv[v, V_STUCK_RING]
                hi = lo
                for k in range(1, n_stuck):
                    d_k = fv[v, V_STUCK_RING + k]
                    if d_k < lo:
                        lo = d_k
                    elif d_k > hi:
                        hi = d_k
                # ... unless the valve is at or below its seat level with the last command pushing it down:
                # it rests against its lower stop, as commanded (a noise-free reading of a valve that
                # lands hard on the stop while the desired lift still comes down to the seat)
                resting = y <= seat and servo_out[v] < 0.0
                if hi - lo > g[G_STUCK_MOVE_MM] and not resting:
                    faults |= VFAULT_LVDT_STUCK
            if y > envelope_mm[v, env_idx] + g[G_ENVELOPE_TOL_MM]:
                faults |= VFAULT_PISTON_ENVELOPE
            iv[v, I_FAULTS] = faults

        distrusted = (faults & VFAULT_SEAT_NOW) != 0
        seat_now = seat_all or distrusted
        if seat_now:
            mode = MODE_SEAT
            iv[v, I_ARMED] = 0
            if distrusted:
                iv[v, I_SEAT_HOLD] = 1
        hold = iv[v, I_SEAT_HOLD] != 0

        # ---- state machine and reference of the inner loop
        if seat_now:
            pass
        elif mode == MODE_SEAT:
            if ready and iv[v, I_ARMED] == 1:
                # The ramp starts V_T0 before open_deg: it crosses the seat at open_deg.
                time_to_open = (fv[v, V_OPEN_ABS] - theta_hat) / omega - fv[v, V_T0]
                if time_to_open <= pre_s + 0.5 * dt:
                    if time_to_open < pre_s - 0.5e-3:
                        iv[v, I_ARMED] = 0
                        iv[v, I_MISSED] = 1
                        flags |= FLAG_MISSED
                    else:
                        mode = MODE_OPENING
                        iv[v, I_SEAT_HOLD] = 0  # a retry, if the LVDT was stuck
                        hold = False
                        # Late (or early) by a fraction of a tick: play the segment that much ahead.
                        fv[v, V_PHI] = (pre_s - time_to_open) / dt
                        iv[v, I_J] = 0
                        iv[v, I_ARMED] = 0
                        iv[v, I_SAT_COUNT] = 0
                        iv[v, I_REC_J0] = 0
                        iv[v, I_REC_END0] = iv[v, I_SEG_N0] + iv[v, I_TAIL]
                        fv[v, V_SEG_FROM] = seat
                        fv[v, V_SEG_TO] = fv[v, V_LIFT]
                        fv[v, V_SEG_I_FROM] = fv[v, V_I_SEAT]
                        fv[v, V_SEG_I_TO] = fv[v, V_I_LIFT]
                        fv[v, V_ACTIVE_OPEN_ABS] = fv[v, V_OPEN_ABS]
        elif mode == MODE_LIFT:
            if ready:
                # The ramp ends V_T0 after close_deg: it crosses the seat at close_deg.
                time_to_close = (fv[v, V_CLOSE_ABS] - theta_hat) / omega + fv[v, V_T0]
                if time_to_close <= fv[v, V_RAMP_S] + pre_s + 0.5 * dt:
                    mode = MODE_CLOSING
                    fv[v, V_PHI] = (fv[v, V_RAMP_S] + pre_s - time_to_close) / dt
                    iv[v, I_J] = 0
                    iv[v, I_SAT_COUNT] = 0
                    iv[v, I_REC_J1] = 0
                    iv[v, I_REC_END1] = iv[v, I_SEG_N1] + iv[v, I_TAIL]
                    fv[v, V_SEG_FROM] = fv[v, V_LIFT]
                    fv[v, V_SEG_TO] = seat
                    fv[v, V_SEG_I_FROM] = fv[v, V_I_LIFT]
                    fv[v, V_SEG_I_TO] = fv[v, V_I_SEAT]
                    fv[v, V_ACTIVE_CLOSE_ABS] = fv[v, V_CLOSE_ABS]

        if mode == MODE_OPENING or mode == MODE_CLOSING:
            j = iv[v, I_J]
            k = 0 if mode == MODE_OPENING else 1
            n_seg = iv[v, I_SEG_N0 + k]
            x = j + fv[v, V_PHI]
            p = _at(seg_p, v, k, n_seg, x)
            desired = fv[v, V_SEG_FROM] + (fv[v, V_SEG_TO] - fv[v, V_SEG_FROM]) * p
            level = fv[v, V_SEG_I_FROM] + (fv[v, V_SEG_I_TO] - fv[v, V_SEG_I_FROM]) * p
            if predict:  # the error the valve had last, decayed
                y = desired - g[G_PREDICT] * fv[v, V_PREV_E]
            r_inner = desired + _at(seg_corr, v, k, n_seg, x) + level
            e = desired - y
        else:
            desired = fv[v, V_LIFT] if mode == MODE_LIFT else seat
            if predict:  # the error the valve had last, decayed
                y = desired - g[G_PREDICT] * fv[v, V_PREV_E]
            e = desired - y
            integ_slot = V_I_LIFT if mode == MODE_LIFT else V_I_SEAT
            if not frozen and faults == 0 and not seat_all and not hold:  # a faulty measurement must not wind the integrator up
                fv[v, integ_slot] += g[G_PID_KI] * dt * e
            r_inner = desired + g[G_PID_KP] * e + fv[v, integ_slot] + g[G_PID_KD] * (e - fv[v, V_PREV_E]) / dt

        servo = kp_inner * (r_inner - y)
        if distrusted or hold:  # at least the retract speed down, more if the law asks for more
            servo = min(servo, -g[G_RETRACT_V])
        if servo > limit:
            servo = limit
            if mode == MODE_OPENING or mode == MODE_CLOSING:
                iv[v, I_SAT_COUNT] += 1
        elif servo < -limit:
            servo = -limit
            if mode == MODE_OPENING or mode == MODE_CLOSING:
                iv[v, I_SAT_COUNT] += 1
        servo_out[v] = servo
        desired_out[v] = desired
        if predict:
            desired_out[v] = r_inner  # a prediction's setpoint for a plant closing the inner loop itself
            fv[v, V_PREV_E] = e
            fv[v, V_DESIRED] = desired
            if mode == MODE_OPENING or mode == MODE_CLOSING:
                iv[v, I_J] += 1
                if iv[v, I_J] >= iv[v, I_SEG_N0 if mode == MODE_OPENING else I_SEG_N1]:
                    mode = MODE_LIFT if mode == MODE_OPENING else MODE_SEAT
            iv[v, I_MODE] = mode
            continue

        # ---- error records of the last opening and closing: the segment and a tail after it (with the
        # reference the inner loop effectively had, the clipped command's, and the measured lift beside
        # them: the plant's answer to what it got, for the model check)
        for k in range(2):
            rj = iv[v, I_REC_J0 + k]
            if rj < iv[v, I_REC_END0 + k]:
                seg_err[v, k, rj] = e
                seg_err[v, 2 + k, rj] = y + servo / kp_inner
                seg_err[v, 4 + k, rj] = y
                iv[v, I_REC_J0 + k] = rj + 1
                if rj + 1 == iv[v, I_REC_END0 + k]:
                    iv[v, I_DONE] |= DONE_OPEN_RECORDED if k == 0 else DONE_CLOSE_RECORDED
                    flags |= FLAG_SEGMENT_DONE

        # ---- figures: error, peak, crossings (opening / closing angle, landing speed)
        if abs(e) > fv[v, V_M_MAXERR]:
            fv[v, V_M_MAXERR] = abs(e)
        fv[v, V_M_SUMSQ] += e * e
        iv[v, I_M_N] += 1
        if y > fv[v, V_M_PEAK]:
            fv[v, V_M_PEAK] = y
        thr = g[G_THR_MM]  # above the valve seat at 0 mm
        y_prev = fv[v, V_PREV_Y]
        theta_prev = fv[v, V_PREV_THETA]
        if y_prev < thr <= y and (mode == MODE_OPENING or mode == MODE_LIFT):
            frac = (thr - y_prev) / (y - y_prev)
            th = theta_prev + frac * (theta_hat - theta_prev)
            expected = fv[v, V_ACTIVE_OPEN_ABS] + omega * fv[v, V_THR_T_OPEN]
            fv[v, V_M_OPEN_ERR] = _record_max_abs(fv[v, V_M_OPEN_ERR], th - expected)
        if y_prev > thr >= y and (mode == MODE_CLOSING or mode == MODE_SEAT) and fv[v, V_ACTIVE_CLOSE_ABS] > -1e8:
            frac = (y_prev - thr) / (y_prev - y)
            th = theta_prev + frac * (theta_hat - theta_prev)
            expected = fv[v, V_ACTIVE_CLOSE_ABS] - omega * fv[v, V_THR_T_CLOSE]
            fv[v, V_M_CLOSE_ERR] = _record_max_abs(fv[v, V_M_CLOSE_ERR], th - expected)
        seat_thr = g[G_SEAT_THR_MM]
        if y_prev > seat_thr >= y and (mode == MODE_CLOSING or mode == MODE_SEAT):
            landing = (fv[v, V_Y_HIST3] - y) * 1e-3 / (4.0 * dt)  # m/s over the last four ticks
            fv[v, V_M_SEAT_VEL] = _record_max_abs(fv[v, V_M_SEAT_VEL], landing)
        fv[v, V_Y_HIST3] = fv[v, V_Y_HIST2]
        fv[v, V_Y_HIST2] = fv[v, V_Y_HIST1]
        fv[v, V_Y_HIST1] = fv[v, V_Y_HIST0]
        fv[v, V_Y_HIST0] = y
        fv[v, V_PREV_Y] = y
        fv[v, V_PREV_E] = e
        fv[v, V_PREV_THETA] = theta_hat
        fv[v, V_DESIRED] = desired

        # ---- segment end: hand over to the dwell that follows
        if mode == MODE_OPENING or mode == MODE_CLOSING:
            iv[v, I_J] += 1
            if iv[v, I_J] >= iv[v, I_SEG_N0 if mode == MODE_OPENING else I_SEG_N1]:
                iv[v, I_DONE] |= DONE_OPENED if mode == MODE_OPENING else DONE_SEATED
                flags |= FLAG_SEGMENT_DONE
                mode = MODE_LIFT if mode == MODE_OPENING else MODE_SEAT
        iv[v, I_MODE] = mode
    word = 0
    for v in range(n_valves):
        word |= iv[v, I_FAULTS] << valve_fault_shift(v)
        tick_out[2 + v] = iv[v, I_MODE]
    tick_out[0] = word
    tick_out[1] = int(g[G_CYCLE])
    return flags


@numba.njit(cache=True, inline="always")
def _hist_at(hist, mask, x):
    """The crank history at a fractional logical tick x (>= 0), linear in between."""
    i0 = int(x)
    f = x - i0
    a = hist[i0 & mask]
    return a + (hist[(i0 + 1) & mask] - a) * f


@numba.njit(cache=True)
def predict_crank(hist, hist_n, theta_now, step_deg, out):
    """out[j]: the unwrapped crank angle predicted j+1 ticks from now. hist: a ring (a power of two long) of
    the unwrapped angle the tracker measured each tick, hist_n ticks of it recorded, the newest theta_now.
    The firing ripple repeats with the cycle, so the crank is predicted to travel as it did one cycle
    (720 deg) before, at the same crank angle, time-scaled by the ratio of its mean speed now to then
    (the angles travelled over the last quarter cycle and over the same quarter a cycle before), blended
    in from the constant step_deg a tick over the first BLEND_TICKS. With less than a cycle and a quarter
    of history, at step_deg alone."""
    n_out = out.shape[0]
    for j in range(n_out):  # the constant speed: what is blended from, and all there is without history
        out[j] = theta_now + step_deg * (j + 1)
    size = hist.shape[0]
    mask = size - 1
    oldest = hist_n - size if hist_n > size else 0
    newest = hist_n - 1
    target = theta_now - 720.0
    if hist_n < 2 or hist[oldest & mask] > target:
        return
    lo, hi = oldest, newest  # hist[lo] <= target < hist[hi]: the angle increases tick by tick
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if hist[mid & mask] <= target:
            lo = mid
        else:
            hi = mid
    a, b = hist[lo & mask], hist[hi & mask]
    f = lo + ((target - a) / (b - a) if b > a else 0.0)  # the tick, fractional, one cycle ago
    period = newest - f  # ticks of the last cycle
    window = int(period / 4.0)
    if window < 1 or f - window < oldest:
        return
    then = target - _hist_at(hist, mask, f - window)
    now = theta_now - hist[(newest - window) & mask]
    scale = now / then if then > 0.0 else 1.0
    for j in range(n_out):
        x = f + scale * (j + 1)
        wraps = 0.0
        while x > newest:
            x -= period
            wraps += 720.0
        w = (j + 1) / BLEND_TICKS if j + 1 < BLEND_TICKS else 1.0
        out[j] = (1.0 - w) * out[j] + w * (theta_now + _hist_at(hist, mask, x) + wraps - target)


@numba.njit(cache=True)
def predict_commands(g, fv, iv, seg_p, seg_corr, seg_err, envelope_mm, dt, error_decay, pg, pfv, piv, lvdt_mm, servo,
                     desired, tick_out, out, gain_out, crank_hist, crank_hist_n, crank_pred):
    """out[j]: the setpoints of the j+1-th tick from now, per valve either the inner loop's reference
    (mm, where gain_out[v] is the inner gain: the plant applies gain (reference - its latest LVDT reading),
    clipped to the servo limit, closing the inner loop itself) or the servo command (V, where gain_out[v]
    is 0: a valve the law seats without trusting its LVDT, or holds without a loop around it). On a ramp
    the reference (the profile, the learned correction, the dwell levels) depends on no reading, so a
    played entry is the command the law would give; on a dwell the regulator's feedback is predicted.
    The law runs on copies (pg, pfv, piv, and the scratch outputs) so that nothing of the real state
    changes. The crank is predicted from its history (predict_crank: as it went a cycle before, at the
    tracked speed without one), each tick dt long, and each valve's
    tracking error to be the one it had at the last sample shrinking by error_decay a tick (its lift
    predicted as the desired lift less that error): the dwell regulator's proportional and derivative
    terms of a played prediction are the last measured error's, decaying, which keeps delayed feedback
    from driving a loop unstable that plays old predictions. Repeating the last cycle's error record
    instead would feed that error forward once more every cycle, a second, undesigned learning law. The
    rest is the law itself: the dwell levels and their integrators, the segment triggers, the limit.
    What Python does between ticks is not predicted: a valve that seats within the horizon stays seated
    (its next event is armed by Python), and a closing segment starts from the closing buffers as they
    are (the last closing of the valve, until Python loads the next at the end of the opening)."""
    pg[:] = g
    pfv[:, :] = fv
    piv[:, :] = iv
    pg[G_PREDICT] = error_decay
    pg[G_DT] = dt
    step_deg = g[G_OMEGA_HAT] * dt if g[G_READY] == 1.0 else 0.0
    theta_now = g[G_THETA_UNWRAP]
    valid = crank_hist_n > 0 and crank_hist[(crank_hist_n - 1) & (crank_hist.shape[0] - 1)] == theta_now
    predict_crank(crank_hist, crank_hist_n if valid else 0, theta_now, step_deg, crank_pred[:out.shape[0]])
    for v in range(gain_out.shape[0]):  # faults stay as they are over the prediction
        open_loop = (iv[v, I_FAULTS] & VFAULT_SEAT_NOW) != 0 or iv[v, I_SEAT_HOLD] != 0
        gain_out[v] = 0.0 if open_loop else g[G_KP_INNER]
    for j in range(out.shape[0]):
        crank = g[G_LAST_CRANK] + (crank_pred[j] - theta_now)
        crank -= 720.0 * math.floor(crank / 720.0)
        control_tick(pg, pfv, piv, seg_p, seg_corr, seg_err, envelope_mm, lvdt_mm, crank, servo, desired, tick_out)
        for v in range(servo.shape[0]):
            out[j, v] = servo[v] if gain_out[v] == 0.0 else desired[v]


class ValveFigures(NamedTuple):
    """One valve's figures of the cycle just completed, as the kernel left them."""

    max_abs_error_mm: float
    sum_sq_error_mm2: float
    ticks: int
    peak_lift_mm: float
    open_error_deg: float  # NaN: no opening seen
    close_error_deg: float
    seat_velocity_m_s: float


class KernelState:
    """The arrays control_tick works on, with their layout: the only place that indexes them. The
    controller reads and writes them between ticks through the named methods below; control_tick and
    a compiled loop calling it get the plain arrays (arrays(), tick())."""

    def __init__(self, n_valves: int, segment_ticks: int, tail_ticks: int, envelope_mm: np.ndarray):
        """segment_ticks: the longest segment's ticks (the playback buffers), tail_ticks: how long each
        error record runs on past its segment; envelope_mm: per valve, the highest lift the piston allows
        on a grid of crank angles (configure() gives the grid's step)."""
        self.g = np.zeros(N_G)
        self.fv = np.zeros((n_valves, N_FV))
        self.iv = np.zeros((n_valves, N_IV), dtype=np.int64)
        self.fv[:, V_M_PEAK] = -1e9
        for slot in (V_M_OPEN_ERR, V_M_CLOSE_ERR, V_M_SEAT_VEL, V_D_OPEN_ERR, V_D_CLOSE_ERR, V_D_SEAT_VEL):
            self.fv[:, slot] = math.nan
        self.fv[:, V_ACTIVE_CLOSE_ABS] = -1e9
        self.fv[:, V_ACTIVE_OPEN_ABS] = -1e9
        self.iv[:, I_TAIL] = tail_ticks
        self.seg_p = np.zeros((n_valves, 2, segment_ticks))
        self.seg_corr = np.zeros((n_valves, 2, segment_ticks))
        # per direction k: the error record (k), the inner reference (2 + k) and the measured lift (4 + k)
        self.seg_err = np.zeros((n_valves, 6, segment_ticks + tail_ticks))
        self.envelope_mm = envelope_mm
        self.lvdt_mm = np.zeros(n_valves)
        self.servo_v = np.zeros(n_valves)  # the tick's outputs
        self.desired_mm = np.zeros(n_valves)
        self.tick_out = np.zeros(2 + n_valves, dtype=np.int64)
        # predict(): copies of the state and outputs to run on, and the predicted commands
        self._scratch = (np.zeros_like(self.g), np.zeros_like(self.fv), np.zeros_like(self.iv), np.zeros(n_valves),
                         np.zeros(n_valves), np.zeros(n_valves), np.zeros_like(self.tick_out))
        self._predicted = np.zeros((1, n_valves))
        self._predicted_gain = np.zeros(n_valves)
        # the unwrapped crank angle of every tick (a ring), which predictions extrapolate the crank from
        self.crank_hist = np.zeros(CRANK_HISTORY_TICKS)
        self.crank_hist_n = 0
        self._crank_pred = np.zeros(1)

    def configure(self, *, dt_s: float, crank_alpha: float, crank_beta: float, kp_inner_v_per_mm: float,
                  servo_limit_v: float, pid_kp: float, pid_ki_per_s: float, pid_kd_s: float, pre_s: float,
                  crossing_threshold_mm: float, seat_threshold_mm: float, lvdt_valid_mm: tuple[float, float],
                  stuck_ticks: int, stuck_move_mm: float, envelope_tolerance_mm: float, max_deg_per_tick: float,
                  envelope_step_deg: float, seat_level_mm: float, retract_v: float,
                  speed_trip_deg_s: tuple[float, float] = (0.0, math.inf),
                  speed_clear_deg_s: tuple[float, float] = (0.0, math.inf), speed_confirm_ticks: int = 1) -> None:
        """The gains, thresholds and limits, before the first tick; every valve starts desiring its seat.
        The speed fault trips when the tracked speed stays outside speed_trip_deg_s (lo, hi) for
        speed_confirm_ticks ticks and clears when it stays inside speed_clear_deg_s as long (the
        defaults: no speed range)."""
        if not (0.0 <= speed_trip_deg_s[0] <= speed_clear_deg_s[0] < speed_clear_deg_s[1] <= speed_trip_deg_s[1]):
            raise ValueError(f"speed bands: need trip lo <= clear lo < clear hi <= trip hi, got {speed_trip_deg_s}"
                             f" and {speed_clear_deg_s}")
        if type(speed_confirm_ticks) is not int or speed_confirm_ticks < 1:
            raise ValueError(f"speed_confirm_ticks must be a positive integer, got {speed_confirm_ticks!r}")
        g = self.g
        g[G_SPEED_TRIP_LO], g[G_SPEED_TRIP_HI] = speed_trip_deg_s
        g[G_SPEED_CLEAR_LO], g[G_SPEED_CLEAR_HI] = speed_clear_deg_s
        g[G_SPEED_CONFIRM] = speed_confirm_ticks
        g[G_DT] = dt_s
        g[G_ALPHA], g[G_BETA] = crank_alpha, crank_beta
        g[G_KP_INNER] = kp_inner_v_per_mm
        g[G_SERVO_LIMIT] = servo_limit_v
        g[G_PID_KP], g[G_PID_KI], g[G_PID_KD] = pid_kp, pid_ki_per_s, pid_kd_s
        g[G_PRE_S] = pre_s
        g[G_THR_MM] = crossing_threshold_mm
        g[G_SEAT_THR_MM] = seat_threshold_mm
        g[G_LVDT_LO], g[G_LVDT_HI] = lvdt_valid_mm
        if not (stuck_ticks == int(stuck_ticks) and stuck_ticks >= 2):
            raise ValueError(f"stuck_ticks must be an integer of at least 2, got {stuck_ticks!r}")
        stuck_ticks = int(stuck_ticks)
        g[G_STUCK_TICKS] = stuck_ticks
        g[G_STUCK_MOVE_MM] = stuck_move_mm
        if self.fv.shape[1] != V_STUCK_RING + stuck_ticks:  # the ring of the stuck rule's window
            self.fv = np.concatenate([self.fv[:, :V_STUCK_RING], np.zeros((self.fv.shape[0], stuck_ticks))], axis=1)
            self._scratch = (self._scratch[0], np.zeros_like(self.fv), *self._scratch[2:])
        g[G_ENVELOPE_TOL_MM] = envelope_tolerance_mm
        g[G_MAX_DEG_PER_TICK] = max_deg_per_tick
        g[G_ENVELOPE_STEP_DEG] = envelope_step_deg
        g[G_SEAT_LEVEL] = seat_level_mm
        g[G_RETRACT_V] = retract_v
        self.fv[:, V_DESIRED] = seat_level_mm

    # ---- the tick
    def arrays(self) -> tuple:
        """What control_tick takes, in its order, less the LVDT and crank inputs:
        (g, fv, iv, seg_p, seg_corr, seg_err, envelope_mm, servo_out, desired_out, tick_out)."""
        return (self.g, self.fv, self.iv, self.seg_p, self.seg_corr, self.seg_err, self.envelope_mm, self.servo_v,
                self.desired_mm, self.tick_out)

    def tick(self, lvdt_mm, crank_deg: float) -> int:
        """One control_tick on these arrays; its flags. servo_v, desired_mm and tick_out hold the rest. The
        tick's unwrapped crank angle goes into crank_hist, which predict() extrapolates the crank from."""
        self.lvdt_mm[:] = lvdt_mm
        g, hist, n = self.g, self.crank_hist, self.crank_hist_n
        mask = CRANK_HISTORY_TICKS - 1
        # the history goes on from the last tick's angle, or starts again (a resync, ticks not run here)
        contiguous = n > 0 and hist[(n - 1) & mask] == g[G_THETA_UNWRAP]
        flags = control_tick(g, self.fv, self.iv, self.seg_p, self.seg_corr, self.seg_err, self.envelope_mm,
                             self.lvdt_mm, float(crank_deg), self.servo_v, self.desired_mm, self.tick_out)
        if not contiguous or flags & FLAG_RESYNC:
            n = 0
        hist[n & mask] = g[G_THETA_UNWRAP]
        self.crank_hist_n = n + 1
        return flags

    def load(self) -> None:
        """Compile (or load from numba's cache) control_tick and predict_commands now, on copies: not on
        the first tick."""
        control_tick(self.g.copy(), self.fv.copy(), self.iv.copy(), self.seg_p[:, :, :2].copy(),
                     self.seg_corr[:, :, :2].copy(), self.seg_err[:, :, :2].copy(), self.envelope_mm,
                     self.lvdt_mm.copy(), 0.0, self.servo_v.copy(), self.desired_mm.copy(), self.tick_out.copy())
        self.predict(1, float(self.g[G_DT]) or 1e-4, 1.0)

    def predict(self, ticks: int, dt_s: float, error_decay: float) -> tuple[np.ndarray, np.ndarray]:
        """The predicted setpoints of the next `ticks` ticks and the inner gains they go with
        (predict_commands, each valve's error taken to shrink by error_decay a tick): shapes (ticks,
        valves) and (valves,), views of buffers this object reuses, valid until the next call. The state
        is not changed."""
        p = self._predicted
        if ticks > p.shape[0]:
            p = self._predicted = np.zeros((ticks, self.fv.shape[0]))
        out = p[:ticks]
        if ticks > self._crank_pred.shape[0]:
            self._crank_pred = np.zeros(ticks)
        s = self._scratch
        predict_commands(self.g, self.fv, self.iv, self.seg_p, self.seg_corr, self.seg_err, self.envelope_mm, dt_s,
                         error_decay, s[0], s[1], s[2], s[3], s[4], s[5], s[6], out, self._predicted_gain,
                         self.crank_hist, self.crank_hist_n, self._crank_pred)
        return out, self._predicted_gain

    def start(self, crank_deg: float) -> None:
        """Before the first tick: the crank tracker starts from this angle, in no cycle yet."""
        self.g[G_LAST_CRANK] = crank_deg
        self.g[G_THETA_UNWRAP] = crank_deg
        self.g[G_CYCLE] = 0.0
        self.g[G_CYCLE_TRAVEL] = self.g[G_CYCLE_TIME] = 0.0

    def set_tick(self, dt_s: float, frozen: bool) -> None:
        """This tick's period and whether every valve's learning (and integrator) is frozen."""
        self.g[G_DT] = dt_s
        self.g[G_FROZEN] = 1.0 if frozen else 0.0

    # ---- the crank tracker and the cycle
    @property
    def cycle(self) -> int:
        return int(self.g[G_CYCLE])

    @property
    def tracker_ready(self) -> bool:
        return self.g[G_READY] == 1.0

    @property
    def theta_hat_deg(self) -> float:
        """The tracked crank angle, cumulative since the start (cycle c spans (c - 1) * 720 to c * 720)."""
        return float(self.g[G_THETA_HAT])

    @property
    def omega_hat_deg_s(self) -> float:
        return float(self.g[G_OMEGA_HAT])

    @property
    def pre_s(self) -> float:
        """How long before a ramp's start its segment begins (the flat start)."""
        return float(self.g[G_PRE_S])

    @property
    def kp_inner_v_per_mm(self) -> float:
        return float(self.g[G_KP_INNER])

    @property
    def speed_fault(self) -> int:
        """SPEED_IN_RANGE, SPEED_OVER or SPEED_UNDER: the speed fault as the last tick left it."""
        return int(self.g[G_SPEED_FAULT])

    def done_cycle_rpm_mean(self) -> float | None:
        """The mean speed of the cycle just completed: its measured crank travel over its time (rpm);
        None before one has."""
        time_s = self.g[G_DONE_CYCLE_TIME]
        return float(self.g[G_DONE_CYCLE_TRAVEL] / (6.0 * time_s)) if time_s > 0.0 else None

    def done_cycle(self) -> tuple[int, int, float]:
        """The cycle just completed: (its number, its ticks, its duration in s)."""
        ticks = self.g[G_DONE_CYCLE_TICKS]
        return int(self.g[G_DONE_CYCLE]), int(ticks), float(ticks * self.g[G_DT])

    def done_figures(self, v: int) -> ValveFigures:
        fv = self.fv[v]
        return ValveFigures(float(fv[V_D_MAXERR]), float(fv[V_D_SUMSQ]), int(self.iv[v, I_D_N]), float(fv[V_D_PEAK]),
                            float(fv[V_D_OPEN_ERR]), float(fv[V_D_CLOSE_ERR]), float(fv[V_D_SEAT_VEL]))

    # ---- per valve
    def mode(self, v: int) -> int:
        return int(self.iv[v, I_MODE])

    def done_bits(self, v: int) -> int:
        """DONE_* bits: what happened to the valve in the last tick."""
        return int(self.iv[v, I_DONE])

    def missed(self, v: int) -> bool:
        """The valve could not start its opening in time in the last tick."""
        return bool(self.iv[v, I_MISSED])

    def is_armed(self, v: int) -> bool:
        return self.iv[v, I_ARMED] == 1

    def arm(self, v: int) -> None:
        """Let the valve start the event set_event gave it (with its opening segment loaded)."""
        self.iv[v, I_ARMED] = 1

    def disarm(self, v: int) -> None:
        self.iv[v, I_ARMED] = 0

    def set_event(self, v: int, *, open_abs_deg: float, close_abs_deg: float, lift_mm: float,
                  lift_integrator_mm: float) -> None:
        """The valve's next event, its angles cumulative as theta_hat_deg, with the lift dwell's integrator."""
        fv = self.fv
        fv[v, V_OPEN_ABS] = open_abs_deg
        fv[v, V_CLOSE_ABS] = close_abs_deg
        fv[v, V_LIFT] = lift_mm
        fv[v, V_I_LIFT] = lift_integrator_mm

    def close_now(self, v: int) -> None:
        """A valve in its lift dwell closes as soon as the speed is known (its closing angle is gone)."""
        self.fv[v, V_CLOSE_ABS] = -1e9

    def load_segment(self, v: int, k: int, shape: np.ndarray, correction_mm: np.ndarray, *, seat_offset_s: float,
                     threshold_time_s: float, ramp_s: float) -> None:
        """The segment of direction k (0 opening, 1 closing) to play: its unit shape and correction per
        tick, the seat offset of its ramp and the time from the seat to the threshold crossing; ramp_s,
        the ramp time, only counts for a closing (it times the closing's start)."""
        n, room = shape.size, self.seg_p.shape[2]
        if n > room:
            raise ValueError(f"segment of {n} ticks: the buffers hold {room}")
        if correction_mm.shape != shape.shape:
            raise ValueError(f"correction of {correction_mm.size} ticks for a segment of {n}")
        self.seg_p[v, k, :n] = shape
        self.seg_corr[v, k, :n] = correction_mm
        self.iv[v, I_SEG_N0 + k] = n
        fv = self.fv
        fv[v, V_T0] = seat_offset_s
        if k == 0:
            fv[v, V_THR_T_OPEN] = threshold_time_s
        else:
            fv[v, V_RAMP_S] = ramp_s
            fv[v, V_THR_T_CLOSE] = threshold_time_s

    def error_record(self, v: int, k: int, ticks: int) -> np.ndarray:
        """The recorded error (mm) of the last segment of direction k and its tail: its first `ticks`."""
        return self.seg_err[v, k, :ticks]

    def response_record(self, v: int, k: int, ticks: int) -> tuple[np.ndarray, np.ndarray]:
        """The reference the inner loop effectively had (the measured lift plus the command sent over the
        loop's gain: the clipped command's) and the measured lift (mm) over the same record: their first
        `ticks`."""
        return self.seg_err[v, 2 + k, :ticks], self.seg_err[v, 4 + k, :ticks]

    def saturated_ticks(self, v: int) -> int:
        """Ticks of the last segment whose command hit the servo limit."""
        return int(self.iv[v, I_SAT_COUNT])

    def set_saturation_fault(self, v: int, on: bool) -> None:
        if on:
            self.iv[v, I_FAULTS] |= VFAULT_SATURATION
        else:
            self.iv[v, I_FAULTS] &= ~VFAULT_SATURATION

    def lift_integrator_mm(self, v: int) -> float:
        return float(self.fv[v, V_I_LIFT])

    def seat_integrator_mm(self, v: int) -> float:
        return float(self.fv[v, V_I_SEAT])

    def set_seat_integrator_mm(self, v: int, mm: float) -> None:
        self.fv[v, V_I_SEAT] = mm

    def zero_integrators(self, v: int) -> None:
        """The valve's dwell integrators to zero, the levels a running segment blends between too."""
        fv = self.fv
        fv[v, V_I_SEAT] = fv[v, V_I_LIFT] = fv[v, V_SEG_I_FROM] = fv[v, V_SEG_I_TO] = 0.0
