"""KernelState: the named access to the control kernel's arrays."""
import numpy as np
import pytest

from ffva_service import control_kernel as K

SEAT_MM = -0.1


def _state(segment_ticks=10, tail_ticks=3) -> K.KernelState:
    envelope = np.full((4, 1440), 20.0)
    state = K.KernelState(4, segment_ticks, tail_ticks, envelope)
    state.configure(dt_s=1e-4, crank_alpha=0.05, crank_beta=1e-3, kp_inner_v_per_mm=1.0, servo_limit_v=10.0,
                    pid_kp=0.3, pid_ki_per_s=150.0, pid_kd_s=0.0, pre_s=5e-4, crossing_threshold_mm=0.1,
                    seat_threshold_mm=0.05, lvdt_valid_mm=(-4.5, 34.5), stuck_ticks=20, stuck_move_mm=0.5,
                    envelope_tolerance_mm=0.3, max_deg_per_tick=2.4, envelope_step_deg=0.5, seat_level_mm=SEAT_MM,
                    retract_v=1.0)
    return state


def test_the_arrays_have_the_kernels_layout_and_order():
    state = _state()
    g, fv, iv, seg_p, seg_corr, seg_err, envelope, servo, desired, tick_out = state.arrays()
    # fv: the named slots, then the stuck rule's ring of the last stuck_ticks (20) desired lifts
    assert g.shape == (K.N_G,) and fv.shape == (4, K.N_FV + 20) and iv.shape == (4, K.N_IV) and iv.dtype == np.int64
    assert seg_p.shape == seg_corr.shape == (4, 2, 10) and seg_err.shape == (4, 6, 13)  # per direction: error, reference, lift
    assert servo is state.servo_v and desired is state.desired_mm and tick_out.shape == (6,)
    assert K.N_FV == 36 and K.V_STUCK_RING == K.N_FV  # no slot the kernel writes without anyone reading it
    assert state.kp_inner_v_per_mm == 1.0 and state.pre_s == 5e-4 and state.cycle == 0
    assert not state.tracker_ready and all(state.mode(v) == K.MODE_SEAT for v in range(4))


def test_a_first_tick_from_rest_holds_every_seat():
    state = _state()
    state.start(10.0)
    state.set_tick(1e-4, False)
    flags = state.tick([SEAT_MM] * 4, 10.0)
    assert flags == 0 and state.cycle == 1 and state.tick_out.tolist() == [0, 1, 0, 0, 0, 0]
    assert state.desired_mm.tolist() == [SEAT_MM] * 4
    assert state.servo_v.tolist() == [0.0] * 4  # on the seat, no error: no command
    assert state.theta_hat_deg == 10.0 and state.omega_hat_deg_s == 0.0


def test_named_writes_land_where_the_kernel_reads_them():
    state = _state()
    state.set_event(2, open_abs_deg=370.0, close_abs_deg=560.0, lift_mm=4.0, lift_integrator_mm=0.08)
    state.arm(2)
    assert state.is_armed(2) and not state.is_armed(1)
    assert state.lift_integrator_mm(2) == 0.08
    state.close_now(2)
    assert state.fv[2, K.V_CLOSE_ABS] == -1e9 and state.fv[2, K.V_OPEN_ABS] == 370.0
    state.disarm(2)
    assert not state.is_armed(2)
    state.set_seat_integrator_mm(0, -0.02)
    assert state.seat_integrator_mm(0) == -0.02
    state.set_saturation_fault(3, True)
    assert state.iv[3, K.I_FAULTS] == K.VFAULT_SATURATION
    state.set_saturation_fault(3, False)
    assert state.iv[3, K.I_FAULTS] == 0


def test_a_segment_is_loaded_whole_or_refused():
    state = _state()
    shape = np.linspace(0.0, 1.0, 8)
    state.load_segment(1, 1, shape, 0.5 * shape, seat_offset_s=1e-4, threshold_time_s=2e-4, ramp_s=6e-4)
    assert state.seg_p[1, 1, :8].tolist() == shape.tolist() and state.seg_corr[1, 1, 7] == 0.5
    assert state.iv[1, K.I_SEG_N1] == 8 and state.fv[1, K.V_RAMP_S] == 6e-4 and state.fv[1, K.V_THR_T_CLOSE] == 2e-4
    state.load_segment(1, 0, shape, shape, seat_offset_s=1e-4, threshold_time_s=3e-4, ramp_s=9.0)
    assert state.fv[1, K.V_RAMP_S] == 6e-4  # an opening leaves the closing's ramp time alone
    with pytest.raises(ValueError, match="segment of 11 ticks: the buffers hold 10"):
        state.load_segment(0, 0, np.zeros(11), np.zeros(11), seat_offset_s=0.0, threshold_time_s=0.0, ramp_s=0.0)
    with pytest.raises(ValueError, match="correction of 7 ticks for a segment of 8"):
        state.load_segment(0, 0, shape, np.zeros(7), seat_offset_s=0.0, threshold_time_s=0.0, ramp_s=0.0)

