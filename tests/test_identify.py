"""`ffva identify` and the model reload (issue 5): the identification core on synthetic data, then the
live loop over real zenoh: the emulator (lockstep) identified by an `ffva identify` process, its fitted
models against the emulator's linearisation (1 dB, 10 deg up to 200 Hz), the controller on them through
the `ffva simulate` bounds, the refusal while a controller runs, a clean abort, and
POST /api/v1/models/reload on a running controller (takes effect at a cycle; a bad file is 422 and
changes nothing)."""
from __future__ import annotations

import dataclasses
import json
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from scipy import signal as sps

from conftest import Watcher, worst
from ffva_service import identification as ident
from ffva_service import wire
from ffva_service.controller import ControllerConfig, HeadController
from ffva_service.data_dir import identified_q_cutoff_hz, load_model
from ffva_service.design_model import DesignModel
from ffva_service.rig import VALVE_NAMES
from ffva_service.strategy import preset
from ffva_service.tools.checks import failed_checks
from ffva_service.tools.scenarios import builtin_scenarios
from ffva_service.tools.simulate import load_scenario, run
from plant_emulator.linear_model import design_models
from plant_emulator.params import PlantParams
from plant_emulator.plant import ValveHeadPlant
from api.rest_client import RigApiError, RigClient, RigUnreachable
from test_api import TOKEN, Proc, free_port_base, start_api, wait_until

pytestmark = pytest.mark.timeout(180)

REPO_ROOT = Path(__file__).resolve().parents[1]
VALVES = VALVE_NAMES
DENSE_HZ = np.linspace(1.0, 200.0, 400)


def _mismatch(model: DesignModel, reference: DesignModel, freq_hz=DENSE_HZ) -> tuple[float, float]:
    """max |dB| and max |deg| of model / reference over freq_hz."""
    ratio = model.frequency_response(freq_hz) / reference.frequency_response(freq_hz)
    return float(np.max(np.abs(20 * np.log10(np.abs(ratio))))), float(np.max(np.abs(np.degrees(np.angle(ratio)))))


def _lfilter_run(plan: ident.Plan, models: dict, *, noise_mm: float, seed: int) -> np.ndarray:
    """The LVDT of four exact design models driven by the plan's references, with white noise."""
    rng = np.random.default_rng(seed)
    y = np.zeros_like(plan.reference_mm)
    for i, v in enumerate(VALVES):
        m = models[v]
        num = np.concatenate([np.zeros(m.delay_ticks), m.b])
        r = plan.reference_mm[:, i]
        zi = sps.lfilter_zi(num, m.a) * r[0]
        y[:, i] = sps.lfilter(num, m.a, r, zi=zi)[0] + noise_mm * rng.standard_normal(r.size)
    return y


# ---------------------------------------------------------------------------------------- the pure core
def test_excitation_shares_no_line_and_keeps_the_valve_off_its_seat_and_below_the_piston():
    ex = ident.design_excitation()
    bins = [set(b) for b in ex.bins]
    assert all(not (bins[i] & bins[j]) for i in range(4) for j in range(i + 1, 4))
    every = np.array(sorted(set().union(*bins)))
    assert every.min() == 1 and every.max() == 1000 and len(every) > 120  # 1-1000 Hz at 1 Hz
    x = ex.period_signal()
    assert np.allclose(np.abs(x).max(axis=0), ex.amplitude_mm)  # the peak is the amplitude asked for
    plan = ident.plan_run(ex, measure_periods=3)
    ref = plan.reference_mm
    assert np.allclose(ref[0], plan.seat_level_mm, atol=1e-3) and np.allclose(ref[-1], plan.seat_level_mm)
    win = ref[plan.windows[0]:plan.measure_end(0)]
    assert win.min() >= ex.operating_lift_mm - ex.amplitude_mm - 1e-9 and win.max() <= 2.3 + 1e-9
    # No step: the ramps are raised cosines, the excitation fades in and out of the held lift.
    up = ref[:plan.ramp_ticks + 1, 0]
    assert np.max(np.diff(up)) <= (ex.operating_lift_mm - plan.seat_level_mm) * np.pi / 2 / plan.ramp_ticks + 1e-9
    window_start, window_end = plan.windows[0] - plan.settle_ticks, plan.measure_end(0) + plan.fade_ticks
    assert np.allclose(ref[[window_start, window_end - 1]], ex.operating_lift_mm, atol=1e-3)
    # A window extended by a period is the same run up to the end of its measured periods.
    longer = plan.extended(0, 1)
    assert longer.total_ticks == plan.total_ticks + ex.period_ticks
    assert np.array_equal(longer.reference_mm[:plan.measure_end(0)], ref[:plan.measure_end(0)])
    one = ident.plan_run(ident.design_excitation(simultaneous=False), measure_periods=2)
    assert len(one.groups) == 4 and len(set(one.windows)) == 4 and len(one.excitation.bins[0]) == len(every)


def test_excitation_refuses_what_would_seat_the_valve_or_reach_the_piston():
    cases = [(dict(operating_lift_mm=0.6, amplitude_mm=0.3), "the valve must stay off its seat"),
             (dict(operating_lift_mm=6.4, amplitude_mm=0.3), "would reach the piston near TDC: at most 6.5 mm"),
             (dict(band_hz=(0.5, 1000.0)), "band must satisfy 1 <= low < high < 5000 Hz"),
             (dict(band_hz=(1.0, 6000.0)), "band must satisfy"),
             (dict(amplitude_mm=0.0), "amplitude_mm must be positive")]
    for kwargs, message in cases:
        with pytest.raises(ident.IdentificationError, match=message):
            ident.design_excitation(**kwargs)
    with pytest.raises(ident.IdentificationError, match="measure_periods must be an integer of at least 2"):
        ident.plan_run(ident.design_excitation(), measure_periods=1)


def test_the_sampled_model_and_its_fit_agree_and_the_fit_recovers_the_actuator():
    truth = ident.ActuatorFit(650.0, 4.5, ((400.0, 0.7), (550.0, 0.095)), 0.0, 0)
    kw = dict(valve="intake_front", fs_hz=10_000.0, inner_loop_gain_v_per_mm=1.0, operating_lift_mm=2.0,
              holding_servo_v=0.05, source="test")
    model = ident.sampled_inner_loop_model(truth, command_delay_ticks=1, **kw)
    assert (model.delay_ticks, len(model.a) - 1, len(model.b) - 1) == (2, 6, 4)
    # The sampling zeros come from the hold: outside the unit circle on the negative axis, as the linearisation's.
    zeros = np.sort(model.zeros().real)
    assert zeros[0] < -15 and -2.5 < zeros[1] < -1.8
    f = np.geomspace(1, 1000, 40)
    w = 2 * np.pi * f / 1e4
    partial_fractions = ident._closed_loop_response(ident._theta(truth), 2, w, 1e4, 1.0, 1)
    assert np.allclose(partial_fractions, model.frequency_response(f), rtol=1e-8)
    for delay in (0, 2):
        other = ident.sampled_inner_loop_model(truth, command_delay_ticks=delay, **kw)
        assert other.delay_ticks == 1 + delay
        assert np.allclose(ident._closed_loop_response(ident._theta(truth), 2, w, 1e4, 1.0, delay),
                           other.frequency_response(f), rtol=1e-8)
    resp = ident.Response("intake_front", f, model.frequency_response(f), np.full(f.size, 0.999), np.zeros(f.size),
                          3, -np.inf, 0.05)
    fit = ident.fit_actuator(resp, fs_hz=1e4, inner_loop_gain_v_per_mm=1.0)
    assert fit.kv_mm_per_s_per_v == pytest.approx(650.0, rel=1e-3) and fit.p0_per_s == pytest.approx(4.5, rel=2e-2)
    assert np.allclose(fit.pairs, truth.pairs, rtol=1e-3)
    with pytest.raises(ident.IdentificationError, match="order must be odd"):
        ident.fit_actuator(resp, fs_hz=1e4, inner_loop_gain_v_per_mm=1.0, order=4)


def test_estimate_on_exact_models_with_noise_and_a_spoiled_period():
    models = design_models(PlantParams.built(), operating_lift_mm=2.0)
    plan = ident.plan_run(ident.design_excitation(), measure_periods=3)
    y = _lfilter_run(plan, models, noise_mm=0.005, seed=4)
    responses = ident.estimate_responses(plan, plan.reference_mm, y)
    for v in VALVES:
        r = responses[v]
        assert r.periods == 3 and r.coherence.min() > 0.9
        g = models[v].frequency_response(r.freq_hz)
        assert np.all(np.abs(r.response - g) < 5 * r.std_error)  # the error bars are honest ...
        assert np.max(np.abs(r.response / g - 1)[r.freq_hz <= 200]) < 0.03  # ... and small
    # A bad tick spoils its period and the one after it (the settle time before a period counts).
    valid = np.ones(plan.total_ticks, dtype=bool)
    valid[plan.windows[0] + plan.excitation.period_ticks - 100] = False  # near the end of period 0
    assert ident.usable_periods(plan, 0, valid) == [2]
    with pytest.raises(ident.IdentificationError, match="intake_front: 1 whole period"):
        ident.estimate_responses(plan, plan.reference_mm, y, valid=valid)
    # The whole chain on these data: the fit is the model, the 1 kHz q keeps its margin.
    result = ident.identify(plan, plan.reference_mm, y, inner_loop_gain_v_per_mm=1.0)
    for v in VALVES:
        db, deg = _mismatch(result.models[v], models[v])
        assert db < 0.1 and deg < 1.0, (v, db, deg)
    assert result.q.chosen_q_cutoff_hz == 1000.0 and result.q.chosen.margin > 0.2
    json.dumps(result.report(), allow_nan=False)


def test_q_comes_down_when_delta_is_large_and_none_meets_an_impossible_margin():
    models = design_models(PlantParams.built(), operating_lift_mm=2.0)
    f = np.geomspace(1, 1000, 60)
    responses = {}
    for v in VALVES:
        g = models[v].frequency_response(f)
        bump = np.where((f > 600) & (f < 1000), 1.6 * np.exp(-1j * np.radians(60)), 1.0)  # 60 % more, 60 deg late
        responses[v] = ident.Response(v, f, g * bump, np.full(f.size, 0.999), np.zeros(f.size), 3, -np.inf, 0.0)
    cfg = ControllerConfig.at_rate(1e4)
    q = ident.choose_q(models, responses, cfg)
    assert q.controller_q_cutoff_hz == 1000.0 and q.at_controller_q.margin < 0.1
    assert q.chosen_q_cutoff_hz is not None and q.chosen_q_cutoff_hz < 1000.0 and q.chosen.margin >= 0.1
    none = ident.choose_q(models, responses, cfg, required_margin=0.99)
    assert none.chosen_q_cutoff_hz is None and [c.q_cutoff_hz for c in none.candidates][-1] == ident.Q_LOWEST_HZ


def test_models_swap_at_a_cycle_boundary_and_bad_ones_are_refused(rig_params, rig_models):
    controller = HeadController(rig_models, preset("hcci-recompression"), ControllerConfig())
    plant = ValveHeadPlant(rig_params, seed=2)
    sample, _ = plant.reset()

    def step_until(cycle):
        nonlocal sample
        while controller.cycle < cycle:
            command, _ = controller.step(sample, 1e-4)
            sample, _ = plant.step(command)

    step_until(3)
    memories = len(controller.memory)
    other = {v: dataclasses.replace(m, source="reloaded") for v, m in design_models(rig_params, operating_lift_mm=2.0).items()}
    prepared = controller.prepare_models(other)
    assert prepared.update_cache  # the current strategy's shapes are built off the tick
    cycle = controller.schedule_models(prepared)
    assert cycle == 4 and controller.snapshot()["models"]["pending_cycle"] == 4
    step_until(4)
    snap = controller.snapshot()["models"]
    assert snap == {"cycle": 4, "sources": {v: "reloaded" for v in VALVES}, "q_cutoff_hz": 1000.0, "pending_cycle": None}
    assert controller.designs["intake_front"].model.source == "reloaded" and len(controller.memory) >= memories
    # The memories carry on: the cycles after the swap track as a run without it does.
    step_until(8)
    same = HeadController(rig_models, preset("hcci-recompression"), ControllerConfig())
    plant_same = ValveHeadPlant(rig_params, seed=2)
    sample_same, _ = plant_same.reset()
    while same.cycle < 8:
        command, _ = same.step(sample_same, 1e-4)
        sample_same, _ = plant_same.step(command)

    def errors(c):
        return np.array([max(v["max_abs_error_mm"] for v in s["valves"].values()) for s in c.cycle_summaries
                         if s["cycle"] >= 4])

    assert errors(controller).size == 4 and np.max(np.abs(errors(controller) - errors(same))) < 0.005
    with pytest.raises(ValueError, match="has inner-loop gain 2 V/mm, the running loop 1 V/mm"):
        controller.prepare_models(design_models(rig_params, inner_loop_gain_v_per_mm=2.0))
    unstable = dict(rig_models, exhaust_rear=dataclasses.replace(rig_models["exhaust_rear"], a=(1.0, -1.01)))
    with pytest.raises(ValueError, match="model of exhaust_rear is unstable: a pole at"):
        controller.prepare_models(unstable)
    with pytest.raises(ValueError, match="has already started"):
        controller.schedule_models(prepared, at_cycle=controller.cycle)


# ---------------------------------------------------------------------------------------- the live loop
@dataclasses.dataclass
class Rig:
    directory: Path
    port_base: int
    keys: wire.Keys
    emulator: Proc
    report: dict
    models: dict
    out: Path
    wall_s: float

    @property
    def zen(self) -> list[str]:
        return ["--rig", self.keys.rig, "--zenoh-port-base", str(self.port_base)]


def _ffva(args: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", *args], cwd=REPO_ROOT, capture_output=True,
                          text=True, **kw)


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    """An emulator (lockstep, the built-in rig) identified by `ffva identify --json`; the emulator keeps
    running for the tests after it."""
    directory = tmp_path_factory.mktemp("identify")
    port_base, keys = free_port_base(), wire.Keys("t" + uuid.uuid4().hex[:12])
    zen = ["--rig", keys.rig, "--zenoh-port-base", str(port_base)]
    emulator = Proc("emulator", ["emulator", "--mode", "lockstep", "--quiet", *zen], directory)
    try:
        out = directory / "models"
        t0 = time.monotonic()
        proc = _ffva(["identify", "--out", str(out), "--json", *zen], timeout=120)
        wall_s = time.monotonic() - t0
        assert proc.returncode == 0, proc.stderr
        assert re.search(r"100% (\d+)/\1 ticks", proc.stderr), proc.stderr  # 33900, more if periods were added
        report = json.loads(proc.stdout)
        models = {v: load_model(out / f"{v}.json") for v in VALVES}
        yield Rig(directory, port_base, keys, emulator, report, models, out, wall_s)
    finally:
        emulator.stop()


def test_identified_models_match_the_emulators_linearisation_up_to_200_hz(identified):
    report = identified.report
    assert sorted(Path(p).name for p in report["files"]) == sorted([f"{v}.json" for v in VALVES] + ["identification.json"])
    assert json.loads((identified.out / "identification.json").read_text())["q"] == report["q"]
    # The emulator runs the built-in build; its linearisation at the identification's operating point.
    truth = design_models(PlantParams.built(), operating_lift_mm=report["excitation"]["operating_lift_mm"])
    figures = {}
    for v in VALVES:
        model, r = identified.models[v], report["valves"][v]
        assert (model.delay_ticks, len(model.a) - 1, len(model.b) - 1) == (2, 6, 4)
        assert model.source.startswith("ffva identify: multisine 1-1000 Hz about 2 mm")
        db, deg = _mismatch(model, truth[v])
        freq = np.array(r["measured"]["freq_hz"])
        coherence = np.array(r["measured"]["coherence"])
        figures[v] = (round(db, 3), round(deg, 2), round(float(coherence[freq <= 200].min()), 4),
                      round(float(coherence.min()), 4))
        assert db <= 1.0 and deg <= 10.0, (v, db, deg)
        assert coherence[freq <= 200].min() > 0.95 and r["lines_coherent"] == r["lines"]
    q = report["q"]
    assert q["chosen_q_cutoff_hz"] == 1000.0 and q["candidates"][0]["margin"] >= q["required_margin"] == 0.1
    print(f"\nidentify: {identified.wall_s:.1f} s; per valve (max dB, max deg up to 200 Hz, min coherence up to 200 Hz,"
          f" min coherence): {figures}; q {q['chosen_q_cutoff_hz']:g} Hz margin {q['candidates'][0]['margin']:.3f}")


def test_the_controller_on_the_identified_models_meets_the_simulate_bounds(identified):
    for name in builtin_scenarios():
        out = run(load_scenario(name), models=identified.models)
        assert failed_checks(out["checks"]) == [], name


def test_identify_refuses_while_a_controller_runs(start_controller, open_session, keys, tmp_path, port_base):
    controller = start_controller(tmp_path / "data", "--quiet")
    Watcher(open_session("tool"), keys).linked()
    zen = ["--rig", keys.rig, "--zenoh-port-base", str(port_base)]
    proc = _ffva(["identify", "--out", str(tmp_path / "m"), *zen], timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert f"a controller is running on rig {keys.rig}" in proc.stderr and "--force" in proc.stderr
    assert not (tmp_path / "m").exists()
    forced = _ffva(["identify", "--out", str(tmp_path / "m"), "--force", "--wait-s", "1", *zen], timeout=60)
    assert forced.returncode == 1 and "no plant on rig" in forced.stderr, forced.stderr  # past the check
    assert controller.poll() is None


def _identify_until_20_percent(identified, out: Path) -> subprocess.Popen:
    """`ffva identify --out out` on the identified fixture's rig, returned once it reports 20 % done."""
    proc = subprocess.Popen([sys.executable, "-m", "ffva_service.tools.cli", "identify", "--out", str(out), *identified.zen],
                            cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:
            if " 20% " in line:
                break
    except BaseException:
        proc.kill()
        raise
    return proc


def test_ctrl_c_ramps_the_valves_down_to_their_seats_and_writes_nothing(identified):
    with wire.open_session(wire.zenoh_config("tool", port_base=identified.port_base)) as session:
        watcher = Watcher(session, identified.keys)
        watcher.watch_samples()
        out = identified.directory / "aborted"
        proc = _identify_until_20_percent(identified, out)
        try:
            n_before = len(watcher.samples)
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 130, err
        assert "aborted (interrupted)" in err and "ramped down to the seat level -0.1 mm; nothing written" in err
        assert not out.exists()
        time.sleep(0.5)
        with watcher.cond:
            after = watcher.samples[n_before:]
    answered = [s for s in after if s.fault_flags == 0]  # before the plant's watchdog took over
    held = np.array(answered[-1].lvdt_mm)
    lifted = np.array(watcher.samples[n_before - 1].lvdt_mm)
    assert np.all(lifted > 1.5), lifted  # excited about 2 mm when interrupted ...
    assert np.all(np.abs(held - -0.1) < 0.05), held  # ... seated by the ramp before it stopped answering


def test_reload_through_the_api_takes_effect_at_a_cycle_and_a_bad_file_changes_nothing(identified):
    data = identified.directory / "data"
    procs = [Proc("controller", ["controller", "--data-dir", str(data), "--quiet", *identified.zen],
                  identified.directory)]
    try:
        api, base = start_api(identified.directory, identified.port_base, identified.keys.rig)
        procs.append(api)
        with RigClient(base, token=TOKEN) as client, RigClient(base) as anonymous:
            def rig():
                try:
                    return client.rig().model_dump()
                except (RigApiError, RigUnreachable):
                    return None

            def refused(at_cycle=None) -> RigApiError:
                with pytest.raises(RigApiError) as e:
                    client.reload_models(at_cycle=at_cycle)
                return e.value

            before = wait_until(lambda: (s := rig()) and s["cycle"] >= 3 and s, 60, "cycles under the controller", procs)
            assert before["models"]["cycle"] == 1 and set(before["models"]["sources"].values()) == {"linearisation"}
            with pytest.raises(RigApiError) as unauthorized:
                anonymous.reload_models()
            assert unauthorized.value.status == 401
            for v in VALVES:
                shutil.copy(identified.out / f"{v}.json", data / "models" / f"{v}.json")
            # the identification's choice of q comes with the models (here forced to 900 Hz to tell it apart)
            report = json.loads((identified.out / "identification.json").read_text())
            report["q"]["chosen_q_cutoff_hz"] = 900.0
            (data / "models" / "identification.json").write_text(json.dumps(report))
            reloaded = client.reload_models().model_dump()
            assert reloaded["q_cutoff_hz"] == 900.0
            cycle = reloaded["cycle"]
            assert cycle > before["cycle"]
            assert all(m["source"].startswith("ffva identify") and m["a_order"] == 6 for m in reloaded["models"].values())
            after = wait_until(lambda: (s := rig()) and s["cycle"] > cycle + 3 and s, 60, "the reload cycle", procs)
            assert after["models"]["cycle"] == cycle and after["models"]["pending_cycle"] is None
            assert after["models"]["q_cutoff_hz"] == 900.0
            assert all(s.startswith("ffva identify") for s in after["models"]["sources"].values())
            assert after["memories"] >= before["memories"]  # the learned memories are kept
            history = [c.model_dump() for c in client.cycles(last=64)]
            # None: a valve of that cycle did not track (its figures not valid)
            errors = {c["cycle"]: None if worst(c) is None else round(worst(c), 3) for c in history}
            faults = {c["cycle"]: c["faults"] for c in history if c["faults"]}
            # No relearning transient (in-process: none at all, above). A cycle with a fault, or right after
            # one (a watchdog's seating when a loaded machine stalls the lockstep loop), is explained
            # and not judged; at least two of the reload cycle and the three after it must be.
            judged = [e for c, e in errors.items() if c >= cycle and c not in faults and c - 1 not in faults]
            assert len(judged) >= 2 and all(e is not None and e < 0.2 for e in judged), (errors, faults)
            print(f"\nreload at cycle {cycle}: max error per cycle (mm) {errors}, faults {faults}")
            # A bad file: 422, and the models in force stay as they are.
            (data / "models" / "intake_front.json").write_text("{not json")
            e = refused()
            assert e.status == 422 and e.code == "invalid" and "intake_front.json: not JSON" in e.message, e
            slow = dict(identified.models["intake_front"].to_dict(), fs_hz=5000.0)
            (data / "models" / "intake_front.json").write_text(json.dumps(slow))
            e = refused(at_cycle=after["cycle"] + 5)
            assert e.status == 422 and "is for 5000 Hz" in e.message, e
            unchanged = rig()
            assert unchanged["models"]["cycle"] == cycle and unchanged["models"]["pending_cycle"] is None
            assert all(s.startswith("ffva identify") for s in unchanged["models"]["sources"].values())
            e = refused(at_cycle=0)
            assert e.status == 422 and e.code == "validation", e
    finally:
        for p in reversed(procs):
            p.stop()


def test_the_q_an_identification_chose_is_read_and_checked(tmp_path, rig_models):
    assert identified_q_cutoff_hz(tmp_path, 10_000.0) is None  # no identification: the configured q
    path = tmp_path / "identification.json"
    for chosen, expected in ((800.0, 800.0), (None, None)):
        path.write_text(json.dumps({"q": {"chosen_q_cutoff_hz": chosen}}))
        assert identified_q_cutoff_hz(tmp_path, 10_000.0) == expected
    for text, message in (("{not json", "no q.chosen_q_cutoff_hz"), ('{"q": {}}', "no q.chosen_q_cutoff_hz"),
                          ('{"q": {"chosen_q_cutoff_hz": 7000}}', r"must be a number in \(0, 5000\) Hz")):
        path.write_text(text)
        with pytest.raises(ValueError, match=message):
            identified_q_cutoff_hz(tmp_path, 10_000.0)
    controller = HeadController(rig_models, preset("hcci-recompression"), ControllerConfig())
    prepared = controller.prepare_models(rig_models, q_cutoff_hz=800.0)
    assert prepared.q_cutoff_hz == 800.0 and "cut-off 800 Hz" in prepared.designs["intake_front"].q_label
    assert controller.designs["intake_front"].q_label.endswith("cut-off 1000 Hz")  # nothing in force changed


def test_incoherent_lines_in_the_band_count_as_any_delta_up_to_one(rig_models):
    """A line whose coherence is too low says nothing about Delta there: the margin takes the worst
    |Delta| <= 1 at it, as above the band, instead of skipping it."""
    model = rig_models["intake_front"]
    design = ControllerConfig().repetitive_design(model)
    freq = np.arange(1.0, 1001.0, 10.0)
    g = model.frequency_response(freq)
    coherent = ident.Response("intake_front", freq, g, np.ones(freq.size), np.zeros(freq.size), 3, -60.0, 0.0)
    coherence = np.ones(freq.size)
    coherence[freq > 600] = 0.2  # the band above 600 Hz measured badly
    patchy = dataclasses.replace(coherent, coherence=coherence)
    # the coherent part of the band stops at 600 Hz in both; only the second knows the lines above were measured
    low = dataclasses.replace(coherent, freq_hz=freq[freq <= 600], response=g[freq <= 600],
                              coherence=np.ones(int((freq <= 600).sum())), std_error=np.zeros(int((freq <= 600).sum())))
    exact = ident.robust_margin(design, coherent, np.zeros(freq.size))
    skipped = ident.robust_margin(design, low, np.zeros(low.freq_hz.size))
    counted = ident.robust_margin(design, patchy, np.zeros(freq.size))
    assert counted["incoherent"]["lines"] == int((freq > 600).sum()) and exact["incoherent"]["lines"] == 0
    assert counted["margin"] <= counted["incoherent"]["margin"] < exact["margin"]
    assert counted["margin"] == pytest.approx(min(counted["incoherent"]["margin"], counted["measured"]["margin"],
                                                  counted["above"]["margin"]))
    assert counted["margin"] <= skipped["margin"] + 1e-12


def test_a_frozen_lvdt_seats_its_valve_and_aborts_the_run(identified):
    """The controller's LVDT checks hold in identify too: a reading frozen while the reference moves
    seats that valve (at the retract speed or faster, to the end) and aborts, writing nothing."""
    with wire.open_session(wire.zenoh_config("tool", port_base=identified.port_base)) as session:
        watcher = Watcher(session, identified.keys)
        watcher.watch_samples()
        out = identified.directory / "frozen"
        proc = _identify_until_20_percent(identified, out)
        try:
            reply = list(session.get(identified.keys.plant_control, timeout=10, payload=wire.encode_control_request(
                "set_faults", faults={"lvdt_stuck": [True, False, False, False]})))
            assert reply and reply[0].ok is not None
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
            list(session.get(identified.keys.plant_control, timeout=10, payload=wire.encode_control_request(
                "set_faults", faults={"lvdt_stuck": [False] * 4})))
    assert proc.returncode != 0 and "LVDT of intake_front out of range or frozen" in err, err
    assert not out.exists()
