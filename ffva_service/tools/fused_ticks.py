"""Plant and controller ticks fused in one compiled loop: `ffva simulate`'s fast path.

In process, most ticks need no Python at all: the controller's kernel (control_kernel.control_tick)
raises no flag, the plant's kernel (physics.plant_tick) gets a valid command and nothing is drawn
for faults. `run` steps both kernels back to back over such ticks, exactly as HeadController.step and
ValveHeadPlant.step would (same calls, same arguments, in the same order), and hands back to Python
at the first tick that needs it. A run through here is bit-identical to one through the two step()
methods (tests/test_simulate.py checks it on every built-in scenario's figures).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from ffva_service import control_kernel as K
from plant_emulator import physics
from ffva_service.rig import CYCLE_DEG

# why run() returned
STOPPED_BETWEEN_TICKS = 0  # the budget of quiet plant ticks is spent: the next tick starts afresh
STOPPED_IN_TICK = 1  # the controller's kernel ran for the current sample and needs Python (flags,
#                      a valve fault, a new cycle or a non-finite command); the plant has not stepped


@numba.njit(cache=True)
def _run(max_ticks, g, fv, iv, seg_p, seg_corr, seg_err, envelope_mm, servo, desired, tick_out,
         state, params, work, crank, crank_sched, noise, noise_row, n_sub, dt, deg_per_count, true_err_max):
    """Up to max_ticks quiet ticks; returns (plant ticks taken, why it stopped, the kernel's flags).
    true_err_max: per valve, the running max of |desired - true position| over the answered samples."""
    cycle = tick_out[1]
    n = 0
    lvdt = work[physics.W_LVDT_MM]
    true_mm = work[physics.W_TRUE_MM]
    command = work[physics.W_COMMAND_IN_V]
    n_valves = servo.shape[0]
    while n < max_ticks:
        # the sample, as ValveHeadPlant._sample reads the encoder
        count = math.floor(crank[0] / deg_per_count + 1e-9)
        crank_deg = (count * deg_per_count) % CYCLE_DEG
        flags = K.control_tick(g, fv, iv, seg_p, seg_corr, seg_err, envelope_mm, lvdt, crank_deg, servo, desired,
                               tick_out)
        finite = True
        for i in range(n_valves):
            if not math.isfinite(servo[i]):
                finite = False
        if flags != 0 or tick_out[0] != 0 or tick_out[1] != cycle or not finite:
            return n, STOPPED_IN_TICK, flags
        for i in range(n_valves):
            e = abs(desired[i] - true_mm[i])
            if e > true_err_max[i] or e != e:  # as np.maximum: NaN wins
                true_err_max[i] = e
            command[i] = servo[i]
        physics.plant_tick(state, params, work, crank, crank_sched, noise, noise_row + n, True, True, False, n_sub, dt)
        n += 1
    return n, STOPPED_BETWEEN_TICKS, 0


def load(controller, plant) -> None:
    """Compile (or load from numba's cache) the loop now, running no tick: not inside a timed run."""
    run(controller, plant, 0, np.zeros(plant.kernel_arrays()[0].shape[0]))


def run(controller, plant, max_ticks: int, true_err_max: np.ndarray) -> tuple[int, int, int]:
    """Quiet ticks of `controller` (a HeadController whose begin_quiet_ticks said yes for the current
    sample) on `plant` (a ValveHeadPlant), at most max_ticks (at most plant.quiet_ticks()).
    Returns (plant ticks taken, STOPPED_*, flags); the caller then calls plant.after_quiet_ticks and
    controller.end_quiet_ticks. Updates true_err_max in place, as simulate.run's per-tick bookkeeping does."""
    state, params, work, crank, crank_sched, noise, noise_row, n_sub, dt = plant.kernel_arrays()
    n, why, flags = _run(max_ticks, *controller.kernel_arrays(), state, params, work, crank, crank_sched, noise,
                         noise_row, n_sub, dt, plant.deg_per_count, true_err_max)
    return int(n), int(why), int(flags)
