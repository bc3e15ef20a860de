"""The linear design model against the emulator it was derived from (docs/control-method.md, docs/physics.md)."""
import json

import numpy as np
import pytest

from ffva_service.data_dir import load_model, save_models
from ffva_service.inner_loop import close_inner_loop
from ffva_service.rig import VALVE_NAMES
from plant_emulator.linear_model import design_models, emulated_frequency_response, inner_loop_model
from plant_emulator.params import PlantParams
from plant_emulator.plant import ValveHeadPlant

FREQS_HZ = np.array([2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 125.0, 200.0])


@pytest.fixture(scope="module")
def built_params():
    return PlantParams.built(build_seed=1)


def test_model_matches_the_emulators_small_signal_response_up_to_200_hz(built_params):
    quiet = built_params.with_overrides({"all": {"lvdt_noise_mm": 0.0}})
    measured = emulated_frequency_response(ValveHeadPlant(quiet, seed=0), FREQS_HZ)
    models = design_models(built_params)
    for i, valve in enumerate(VALVE_NAMES):
        ratio = measured[:, i] / models[valve].frequency_response(FREQS_HZ)
        mag_db = 20 * np.log10(np.abs(ratio))
        phase_deg = np.degrees(np.angle(ratio))
        assert np.all(np.abs(mag_db) <= 1.0), f"{valve}: {np.round(mag_db, 2)} dB"
        assert np.all(np.abs(phase_deg) <= 10.0), f"{valve}: {np.round(phase_deg, 1)} deg"
    # ...and the four builds really differ: each model is its own actuator's.
    resp_200 = [abs(models[v].frequency_response([200.0])[0]) for v in VALVE_NAMES]
    assert max(resp_200) - min(resp_200) > 1e-3


def test_model_structure(built_params):
    m = inner_loop_model(built_params.actuators[0], "intake_front")
    assert m.delay_ticks == 2  # one tick of command delay, one of the zero-order hold
    assert len(m.a) == 8 and len(m.b) == 6  # six plant states plus the held command
    assert np.all(np.abs(m.poles()) < 1.0)  # the inner loop is stable
    assert np.any(np.abs(m.zeros()) > 1.0)  # sampling zeros outside the unit circle: not invertible
    assert m.dc_gain == pytest.approx(1.0, abs=0.01)
    assert m.holding_servo_v > 0  # the spool is cracked open to feed the leakage at the held lift
    with pytest.raises(ValueError, match="operating lift must lie in"):
        inner_loop_model(built_params.actuators[0], "intake_front", operating_lift_mm=0.1)
    with pytest.raises(ValueError, match="inner_loop_gain_v_per_mm must be positive"):
        inner_loop_model(built_params.actuators[0], "intake_front", inner_loop_gain_v_per_mm=0.0)


def test_model_files_round_trip_and_bad_files_are_refused(tmp_path, built_params):
    models = design_models(built_params)
    paths = save_models(models, tmp_path)
    assert sorted(p.name for p in paths) == sorted(f"{v}.json" for v in VALVE_NAMES)
    for valve in VALVE_NAMES:
        loaded = load_model(tmp_path / f"{valve}.json")
        assert loaded == models[valve]
    assert not list(tmp_path.glob("*.tmp"))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not JSON"):
        load_model(bad)
    data = models["intake_front"].to_dict()
    bad.write_text(json.dumps({**data, "schema": "other"}))
    with pytest.raises(ValueError, match="schema must be"):
        load_model(bad)
    del data["b"]
    bad.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="missing field 'b'"):
        load_model(bad)


def test_closing_the_inner_loop_of_a_first_order_actuator():
    """x(k+1) = p x + g u, y = x, u = kp (r - y) one tick late: G = g kp z^-2 / (1 - p z^-1 + g kp z^-2);
    with no delay, G = g kp z^-1 / (1 - (p - g kp) z^-1)."""
    p, g, kp = 0.9, 0.5, 0.4
    delay, a, b = close_inner_loop(np.array([[p]]), np.array([g]), np.array([1.0]), inner_loop_gain_v_per_mm=kp,
                                   command_delay_ticks=1)
    assert delay == 2 and a == pytest.approx((1.0, -p, g * kp), abs=1e-12) and b == pytest.approx((g * kp,), abs=1e-12)
    delay, a, b = close_inner_loop(np.array([[p]]), np.array([g]), np.array([1.0]), inner_loop_gain_v_per_mm=kp,
                                   command_delay_ticks=0)
    assert delay == 1 and a == pytest.approx((1.0, -(p - g * kp)), abs=1e-12) and b == pytest.approx((g * kp,), abs=1e-12)
