"""Physics sanity of the emulated valve head, with numbers (docs/physics.md)."""
import math

import numpy as np
import pytest

from ffva_service.rig import FAULT_COMMAND_TIMEOUT, FAULT_LVDT_STUCK, FAULT_SUPPLY_SAG, VALVE_NAMES
from plant_emulator.engine import SpeedSchedule
from plant_emulator.params import ActuatorParams, PlantParams, nominal_actuator
from plant_emulator.plant import ValveHeadPlant

QUIET = {"all": {"lvdt_noise_mm": 0.0}}


def identical_plant(actuator: ActuatorParams, **kw) -> ValveHeadPlant:
    return ValveHeadPlant(PlantParams(actuators=(actuator,) * 4), seed=0, **kw)


def hold(plant, lift_mm, ticks, kp=1.0):
    """Drive all valves to lift_mm with a proportional loop; returns the last sample."""
    sample, _ = plant.reset()
    for k in range(ticks):
        r = lift_mm * min(1.0, k / 200)
        sample, _ = plant.step(kp * (r - np.array(sample.lvdt_mm)))
    return sample


def test_full_open_reaches_the_velocity_the_orifices_allow():
    act = nominal_actuator("intake_front").with_changes(lvdt_noise_mm=0.0)
    plant = identical_plant(act)
    plant.reset()
    area = act.piston_area_mm2 * 1e-6
    ps, pt = act.supply_bar * 1e5, act.tank_bar * 1e5
    checked = 0
    prev_v = 0.0
    for _ in range(40):
        plant.step([10.0] * 4)
        d = plant.diagnostics()
        x_mm, v = d["true_position_mm"][0], d["velocity_m_s"][0]
        accel = (v - prev_v) * plant.fs_hz
        prev_v = v
        if 8.0 <= x_mm <= 16.0:
            # Quasi-steady: equal drops across both lands (both pass the piston's flow plus the leakage
            # from A to B), load = spring + damping + inertia.
            load_pa = (act.spring_preload_n + act.spring_rate_n_per_mm * x_mm + act.viscous_damping_n_s_per_m * v
                       + act.moving_mass_kg * accel) / area
            leak_m3_s = act.leakage_cm3_s_per_bar * 1e-6 / 1e5 * load_pa
            v_orifice = (act.flow_coefficient * math.sqrt((ps - pt - load_pa) / 2) - leak_m3_s) / area
            assert v == pytest.approx(v_orifice, rel=0.02), f"at {x_mm:.2f} mm"
            checked += 1
    assert checked >= 8
    # Sized to the paper: well above the 3 m/s design speed at 206.8 bar.
    assert 5.0 < prev_v < 7.0


def test_seat_holds_the_valve_and_the_piston_separates_below_it():
    plant = ValveHeadPlant(PlantParams.built().with_overrides(QUIET), seed=0)
    plant.reset()
    for _ in range(100):  # zero command: the spring preload keeps every valve on its seat
        plant.step([0.0] * 4)
    d = plant.diagnostics()
    assert np.all(np.abs(d["true_position_mm"]) < 0.01)
    for _ in range(300):  # retract: the piston leaves the valve and stops at the low travel end
        sample, _ = plant.step([-2.0] * 4)
    d = plant.diagnostics()
    assert np.all(d["valve_lift_mm"] == 0.0)
    assert np.all(np.abs(d["true_position_mm"] - (-2.0)) < 0.05)
    assert np.all(np.abs(np.array(sample.lvdt_mm) + 2.0) < 0.05)  # negative readings are real


def test_hydraulic_resonance_is_where_the_parameters_put_it():
    act = nominal_actuator("intake_front").with_changes(lvdt_noise_mm=0.0, leakage_cm3_s_per_bar=0.0)
    plant = identical_plant(act)
    hold(plant, 5.0, 600)
    hold_v = plant.diagnostics()["applied_servo_v"][0]
    # A one-tick kick, then the holding command: the trapped oil column rings.
    plant.step([hold_v + 3.0] * 4)
    trace = []
    for _ in range(400):
        plant.step([hold_v] * 4)
        trace.append(plant.diagnostics()["true_position_mm"][0])
    trace = np.array(trace[40:])  # after the spool has settled
    t = np.arange(trace.size) / plant.fs_hz
    trace = trace - np.polyval(np.polyfit(t, trace, 1), t)
    spectrum = np.abs(np.fft.rfft(trace * np.hanning(trace.size), n=1 << 16))
    f_measured = np.fft.rfftfreq(1 << 16, 1 / plant.fs_hz)[np.argmax(spectrum)]
    area = act.piston_area_mm2 * 1e-6
    va = act.dead_volume_cm3 * 1e-6 + area * (5.0 - act.stop_low_mm) * 1e-3
    vb = act.dead_volume_cm3 * 1e-6 + area * (act.stop_high_mm - 5.0) * 1e-3
    stiffness = act.bulk_modulus_pa * area**2 * (1 / va + 1 / vb) + act.spring_rate_n_per_mm * 1e3
    f_expected = math.sqrt(stiffness / act.moving_mass_kg) / (2 * math.pi)
    assert 450 < f_expected < 650
    assert f_measured == pytest.approx(f_expected, rel=0.03)


def test_two_seeded_runs_are_equal_at_every_tick_and_other_seeds_differ():
    def run(seed):
        plant = ValveHeadPlant(seed=seed, speed=SpeedSchedule.ramp(1, 2, 1000, 2000))
        sample, _ = plant.reset()
        samples, infos = [sample], []
        for k in range(3000):
            cmd = 1.0 * ((4.0 if (k // 500) % 2 else 0.0) - np.array(sample.lvdt_mm))
            sample, info = plant.step(cmd)
            samples.append(sample)
            infos.append(info["true_position_mm"].copy())
        return samples, np.array(infos)

    a, ia = run(7)
    b, ib = run(7)
    assert a == b
    assert np.array_equal(ia, ib)
    c, _ = run(8)
    assert [s.lvdt_mm for s in c] != [s.lvdt_mm for s in a]
    # reset(seed) restarts the same sequence on the same object
    plant = ValveHeadPlant(seed=3)
    first = [plant.step([0.5] * 4)[0] for _ in range(50)]
    plant.reset(seed=3)
    assert [plant.step([0.5] * 4)[0] for _ in range(50)] == first


def test_lvdt_noise_and_converters():
    plant = ValveHeadPlant(seed=1)
    plant.reset()
    readings = np.array([plant.step([0.0] * 4)[0].lvdt_mm for _ in range(4000)])
    sigma = readings[1000:].std(axis=0)
    assert np.all(np.abs(sigma - 0.005) < 0.0007)
    step = 40.0 / 2**16  # 16-bit over the -5..35 mm span
    assert np.allclose(np.round((readings + 5.0) / step) * step - 5.0, readings, atol=1e-12)
    # 14-bit D/A: the applied command is rounded to 20 V / 2^14
    plant.step([1.2345, -0.0001, 20.0, -20.0])
    plant.step([0.0] * 4)
    applied = plant.diagnostics()["applied_servo_v"]
    q = 20.0 / 2**14
    assert applied[0] == pytest.approx(round(1.2345 / q) * q, abs=1e-12)
    assert applied[1] == 0.0
    assert applied[2] == 10.0 and applied[3] == -10.0


def test_crank_encoder_and_speed_schedule():
    plant = ValveHeadPlant(speed=SpeedSchedule.constant(1200.0), seed=0)
    plant.params.engine  # default encoder: 3600 counts/rev, 0.1 deg
    sample, _ = plant.reset()
    angles = [sample.crank_deg]
    for _ in range(10_000):  # 1 s at 1200 rpm = 10 cycles
        sample, info = plant.step([0.0] * 4)
        angles.append(sample.crank_deg)
    assert sample.encoder_count == pytest.approx(1200 / 60 * 3600, rel=0.002)
    assert all(abs(a * 10 - round(a * 10)) < 1e-6 for a in angles)  # 0.1 deg quantisation
    assert max(angles) < 720.0 and min(angles) >= 0.0
    assert abs(info["rpm"] - 1200) <= 0.011 * 1200  # ripple within its 1 %
    # A ramp: cycle 3 -> 5 from 1000 to 2000 rpm
    plant = ValveHeadPlant(speed=SpeedSchedule.ramp(3, 5, 1000, 2000), seed=0)
    plant.reset()
    rpms = []
    while plant.diagnostics()["crank_angle_total_deg"] < 6 * 720:
        rpms.append(plant.step([0.0] * 4)[1]["rpm"])
    assert rpms[0] == pytest.approx(1000, rel=0.011) and rpms[-1] == pytest.approx(2000, rel=0.011)


def test_watchdog_seats_the_valves_and_recovers():
    plant = ValveHeadPlant(PlantParams.built().with_overrides(QUIET), seed=0)
    sample = hold(plant, 6.0, 800)
    assert sample.fault_flags == 0
    trip_tick = None
    for k in range(1, 400):
        sample, info = plant.step(None)
        if sample.fault_flags & FAULT_COMMAND_TIMEOUT and trip_tick is None:
            trip_tick = k
    assert trip_tick == 50  # 5 ms at 10 kHz
    d = plant.diagnostics()
    assert np.all(d["valve_lift_mm"] == 0.0)  # seated
    assert np.all(d["seat_velocity_m_s"] > -1.0)  # at a safe speed (< 1 m/s)
    sample, info = plant.step([0.0] * 4)
    assert not sample.fault_flags & FAULT_COMMAND_TIMEOUT
    assert plant.counters["watchdog_trips"] == 1
    # An invalid command (NaN) counts as missing: the watchdog does not stay cleared by it.
    for _ in range(60):
        sample, _ = plant.step([math.nan] * 4)
    assert sample.fault_flags & FAULT_COMMAND_TIMEOUT
    assert plant.counters["commands_invalid"] == 60


def test_fault_injection():
    plant = ValveHeadPlant(seed=0)
    sample = hold(plant, 4.0, 600)
    plant.set_faults(lvdt_stuck=(True, False, False, False), lvdt_offset_mm=(0.0, 0.5, 0.0, 0.0), supply_sag_bar=50.0)
    stuck_value = sample.lvdt_mm[0]
    readings, true = [], []
    for _ in range(3000):
        sample, info = plant.step([0.0, 0.0, 0.0, 0.0])
        readings.append(sample.lvdt_mm)
        true.append(info["true_position_mm"].copy())
    readings, true = np.array(readings), np.array(true)
    assert np.all(readings[:, 0] == stuck_value)
    assert np.mean(readings[-500:, 1] - true[-500:, 1]) == pytest.approx(0.5, abs=0.002)
    assert sample.fault_flags & FAULT_LVDT_STUCK and sample.fault_flags & FAULT_SUPPLY_SAG
    assert sample.supply_bar == pytest.approx(206.8 - 50.0, abs=0.2)
    # A bad value is rejected and nothing changes.
    before = plant.faults
    with pytest.raises(ValueError, match="drop_sample_frac must be a number in"):
        plant.set_faults(drop_sample_frac=1.5, supply_sag_bar=0.0)
    with pytest.raises(ValueError, match="unknown fault setting"):
        plant.set_faults(lvdt_drift=1.0)
    assert plant.faults == before
    # Dropping: about the asked fraction, reported per tick in info.
    plant.set_faults(drop_sample_frac=0.2, drop_command_frac=0.1)
    dropped = sum(plant.step([0.0] * 4)[1]["sample_dropped"] for _ in range(5000))
    assert 900 < dropped < 1100
    assert 400 < plant.counters["commands_dropped"] < 600


def test_exhaust_gas_pulse_slows_the_opening():
    base = nominal_actuator("intake_front").with_changes(lvdt_noise_mm=0.0)
    with_gas = base.with_changes(gas_force_peak_n=300.0)
    params = PlantParams(actuators=(base, base, with_gas, with_gas))
    plant = ValveHeadPlant(params, seed=0, speed=SpeedSchedule.constant(3000))
    plant.reset()
    while plant.diagnostics()["crank_deg_true"] < 500:  # inside the gas window
        plant.step([0.0] * 4)
    lifts = []
    for _ in range(20):
        _, info = plant.step([3.0] * 4)
        lifts.append(info["true_position_mm"].copy())
    lifts = np.array(lifts)
    assert lifts[-1, 0] > 1.0
    assert lifts[-1, 2] < lifts[-1, 0] - 0.05


def test_build_tolerances_and_overrides():
    a = PlantParams.built(build_seed=1)
    b = PlantParams.built(build_seed=1)
    assert a == b
    masses = np.array([act.moving_mass_kg for act in a.actuators])
    assert len(set(masses)) == 4 and np.all(np.abs(masses / 0.2238 - 1) <= 0.06)
    o = a.with_overrides({"all": {"moving_mass_kg": "x1.1"}, "exhaust_rear": {"bulk_modulus_pa": 1.0e9}})
    assert o.actuators[0].moving_mass_kg == pytest.approx(a.actuators[0].moving_mass_kg * 1.1)
    assert o.actuators[3].bulk_modulus_pa == 1.0e9 and o.actuators[2].bulk_modulus_pa == a.actuators[2].bulk_modulus_pa
    with pytest.raises(ValueError, match="unknown valve"):
        a.with_overrides({"intake_middle": {}})
    with pytest.raises(ValueError, match="unknown actuator parameter"):
        a.with_overrides({"all": {"mass": 1.0}})
    with pytest.raises(ValueError, match="moving_mass_kg must be positive"):
        a.with_overrides({"all": {"moving_mass_kg": -1.0}})
    assert [v for v in VALVE_NAMES] == ["intake_front", "intake_rear", "exhaust_front", "exhaust_rear"]
