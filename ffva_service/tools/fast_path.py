"""Plant and controller ticks fused in one compiled loop: `ffva simulate`'s fast path.

In process, most ticks need no Python at all: the controller's kernel (control_kernel.control_tick)
raises no flag, the plant's kernel (physics.plant_tick) gets a valid command and nothing is drawn
for faults. FastPath steps both kernels back to back over such ticks, exactly as HeadController.step
and ValveHeadPlant.step would (same calls, same arguments, in the same order), and hands back to
Python at the first tick that needs it. The sample's crank angle is read by engine.encoder_reading
and the true error recorded by record_true_error, as on the step-by-step path. A run through here is
bit-identical to one through the two step() methods (tests/test_simulate.py checks it on every
built-in scenario's figures).
"""
from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numba
import numpy as np

from ffva_service import control_kernel as K
from ffva_service.controller import ControllerStatus, HeadController
from ffva_service.rig import VALVE_NAMES, PlantSample
from plant_emulator import engine, physics
from plant_emulator.engine import encoder_reading
from plant_emulator.plant import ValveHeadPlant

# why _run returned
_STOPPED_BETWEEN_TICKS = 0  # the budget of quiet plant ticks is spent: the next tick starts afresh
_STOPPED_IN_TICK = 1  # the controller's kernel ran for the current sample and needs Python (flags,
#                       a valve fault, a new cycle or a non-finite command); the plant has not stepped


@numba.njit(cache=True)
def record_true_error(true_err_max, desired_mm, true_mm):
    """The true-error bookkeeping of `ffva simulate`, for one answered sample: per valve, the running
    max of |desired - true position| (NaN wins, as with np.maximum). Both paths call it."""
    for i in range(true_err_max.shape[0]):
        e = abs(desired_mm[i] - true_mm[i])
        if e > true_err_max[i] or e != e:
            true_err_max[i] = e


@numba.njit(cache=True)
def _run(max_ticks, g, fv, iv, seg_p, seg_corr, seg_err, envelope_mm, servo, desired, tick_out,
         state, params, work, crank, crank_sched, noise, noise_row, n_sub, dt, deg_per_count, true_err_max):
    """Up to max_ticks quiet ticks; returns (plant ticks taken, why it stopped, the kernel's flags)."""
    cycle = tick_out[1]
    n = 0
    lvdt = work[physics.W_LVDT_MM]
    true_mm = work[physics.W_TRUE_MM]
    command = work[physics.W_COMMAND_IN_V]
    n_valves = servo.shape[0]
    while n < max_ticks:
        crank_deg = encoder_reading(crank[0], deg_per_count)[1]
        flags = K.control_tick(g, fv, iv, seg_p, seg_corr, seg_err, envelope_mm, lvdt, crank_deg, servo, desired,
                               tick_out)
        finite = True
        for i in range(n_valves):
            if not math.isfinite(servo[i]):
                finite = False
        if flags != 0 or tick_out[0] != 0 or tick_out[1] != cycle or not finite:
            return n, _STOPPED_IN_TICK, flags
        record_true_error(true_err_max, desired, true_mm)
        for i in range(n_valves):
            command[i] = servo[i]
        physics.plant_tick(state, params, work, crank, crank_sched, noise, noise_row + n, True, True, False, n_sub, dt)
        n += 1
    return n, _STOPPED_BETWEEN_TICKS, 0


def _stamp_cache_with_callees(dispatcher, modules) -> None:
    """numba stamps a cached function with its own file's source only, yet the cached machine code
    holds copies of the compiled functions it calls from other modules: after a change to one of them
    it would load the stale copy (the kernels' array layouts with it). Stamp the cache with those
    modules' sources too, so that such a change compiles the loop afresh."""
    digest = hashlib.sha256()
    for path in (__file__, *(m.__file__ for m in modules)):
        digest.update(Path(path).read_bytes())
    cache_file = getattr(getattr(dispatcher, "_cache", None), "_cache_file", None)
    if cache_file is not None:  # None: no cache (the JIT disabled), nothing stale
        cache_file._source_stamp = digest.hexdigest()


# _run calls control_tick, plant_tick (which calls the crank's kernel) and encoder_reading
_stamp_cache_with_callees(_run, (K, physics, engine))


class FastPath:
    """The compiled loop over one controller and one plant, with its protocol: both sides begin quiet
    ticks (the plant: how many it can take; the controller: whether it may, after this tick's
    preparation), the loop runs them, and both end them (the plant's sample after them; the controller
    finishes the tick the loop stopped in). Compiles (or loads from numba's cache) the loop on
    construction, not inside a timed run."""

    def __init__(self, controller: HeadController, plant: ValveHeadPlant, dt: float):
        self._controller, self._plant, self._dt = controller, plant, dt
        _run(0, *controller.kernel_arrays(), *plant.kernel_arrays(), np.zeros(len(VALVE_NAMES)))

    def answer(self, sample: PlantSample, info: dict,
               true_err_max: np.ndarray) -> tuple[int, PlantSample, dict, np.ndarray, ControllerStatus]:
        """The controller's command and status for `sample` (info: the plant's with it), or for a later
        sample after quiet ticks in the compiled loop. Returns (the quiet ticks taken, the sample and info
        answered, command, status); true_err_max gets record_true_error for each quiet tick."""
        controller, plant = self._controller, self._plant
        quiet = 0
        while True:
            budget = plant.quiet_ticks()
            if not budget or not controller.begin_quiet_ticks(sample, self._dt):
                break
            n, why, flags = _run(budget, *controller.kernel_arrays(), *plant.kernel_arrays(), true_err_max)
            n = int(n)
            if n:
                sample, info = plant.end_quiet_ticks(n)
                quiet += n
            answered = controller.end_quiet_ticks(n, int(flags) if why == _STOPPED_IN_TICK else None, sample)
            if answered is not None:
                return (quiet, sample, info, *answered)
            # stopped between ticks: the next one starts afresh
        return (quiet, sample, info, *controller.step(sample, self._dt))
