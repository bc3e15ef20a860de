"""The fused fast path of `ffva simulate` never raises where step() does not: a failure in the Python
that finishes a tick (the hand-back after the compiled loop) gets step()'s reaction to a failed tick."""
import sys

import numpy as np

from ffva_service import control_kernel as K
from ffva_service.controller import CFAULT_INTERNAL, HeadController
from ffva_service.rig import PlantSample
from ffva_service.tools.simulate import load_scenario, run

FAIL_AT_CYCLE = 4  # the cycle-done tick into this cycle fails


def _run_with_a_failing_tick(monkeypatch, *, fused: bool):
    """simulate.run of `steady` whose _end_tick raises once, in the tick where cycle 3 ends; returns
    (result, [(who reacted, command, status) for every failed tick])."""
    handle = HeadController._handle
    failed = []
    state = {"raised": False}

    def failing_handle(self, flags):
        if flags & K.FLAG_CYCLE_DONE and self.cycle == FAIL_AT_CYCLE and not state["raised"]:
            state["raised"] = True
            raise RuntimeError("a failure in the hand-back, forced by the test")
        return handle(self, flags)

    internal_error = HeadController._internal_error

    def recording_internal_error(self, sample):
        command, status = internal_error(self, sample)
        failed.append((sys._getframe(1).f_code.co_name, command.tolist(), status))
        return command, status

    with monkeypatch.context() as patch:
        patch.setattr(HeadController, "_handle", failing_handle)
        patch.setattr(HeadController, "_internal_error", recording_internal_error)
        out = run(load_scenario("steady"), fused=fused)
    assert state["raised"]
    return out, failed


def test_a_failing_hand_back_gets_the_reaction_step_gives_it(monkeypatch):
    fused, fused_failed = _run_with_a_failing_tick(monkeypatch, fused=True)  # raised nothing out of run()
    plain, plain_failed = _run_with_a_failing_tick(monkeypatch, fused=False)
    # the failure met each path where it finishes that tick: the fused one in its hand-back, not in a step()
    assert [who for who, _, _ in fused_failed] == ["end_quiet_ticks"]
    assert [who for who, _, _ in plain_failed] == ["step"]
    assert fused["fused_ticks"] >= 0.95 * fused["ticks"] and plain["fused_ticks"] == 0
    # the same command (towards the seats) and the same status, with the internal-error fault raised
    (_, fused_cmd, fused_status), (_, plain_cmd, plain_status) = fused_failed[0], plain_failed[0]
    assert fused_cmd == plain_cmd and fused_status == plain_status
    assert fused_status.faults == CFAULT_INTERNAL and fused_status.cycle == FAIL_AT_CYCLE
    assert all(-2.0 <= c < 0.0 for c in fused_cmd)  # every valve driven down (the valves are seated at a cycle's end)
    # and the same run afterwards, figure for figure
    assert fused["counters"]["internal_errors"] == plain["counters"]["internal_errors"] == 1
    assert fused["counters"] == plain["counters"] and fused["plant_counters"] == plain["plant_counters"]
    assert fused["cycles"] == plain["cycles"]
    assert FAIL_AT_CYCLE - 1 not in [r["cycle"] for r in fused["cycles"]]  # its summary was lost with the tick
    assert len(fused["cycles"]) == 12


def test_a_sample_that_fails_the_tick_before_the_loop_is_stepped_under_steps_guard(rig_models):
    from ffva_service.strategy import preset

    controller = HeadController(rig_models, preset("hcci-recompression"))
    bad = PlantSample(7, 0.0, 10.0, 0, (0.0,) * 4, None, 0)  # a supply reading that is no number
    assert controller.begin_quiet_ticks(bad, 1e-4) is False  # not the compiled loop, and no exception
    command, status = controller.step(bad, 1e-4)
    assert status.faults == CFAULT_INTERNAL and status.seq == 7
    np.testing.assert_allclose(command, np.full(4, -0.6))  # kp 1 V/mm x (seat -0.1 mm - 0.5 mm - 0 mm read)
    assert controller.counters["internal_errors"] == 1
