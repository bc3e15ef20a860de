"""`ffva design`: the margin is computed from the measured Delta and says so; the sensitivity has its
notches at the harmonics of the engine cycle."""
import json
import subprocess
import sys

from ffva_service.rig import VALVE_NAMES
from ffva_service.tools.design_report import design_report
from plant_emulator.linear_model import design_models
from plant_emulator.params import PlantParams


def test_report_from_measured_delta():
    rig = PlantParams.built()
    slow = rig.with_overrides({"all": {"moving_mass_kg": "x1.3", "bulk_modulus_pa": "x0.7"}})
    report = design_report(design_models(rig), extra_plants={"30% off": slow})
    for valve in VALVE_NAMES:
        r = report["valves"][valve]
        assert r["model"]["delay_ticks"] == 2
        assert len(r["zero_split"]["b_minus_zeros"]) >= 1
        assert all(abs(complex(*z)) > 1 for z in r["zero_split"]["b_minus_zeros"])
        assert 0.5 < r["robust_margin"]["min"] <= 1.0  # the model is the emulator's own linearisation
        # A plant 30 % off costs margin: the report sees it in the measured Delta, not in an assumption.
        assert r["robust_margin_other_plants"]["30% off"]["min"] < r["robust_margin"]["min"] - 0.2
        assert max(r["delta"]["abs"][:6]) < 0.2  # up to 200 Hz the model matches the emulator
        assert all(h["db"] < -60 for h in r["sensitivity_harmonics"])
        assert r["sensitivity_10hz_as_harmonic"]["db"] < -75  # at least the paper's -75 dB
        assert r["sensitivity_10hz"]["db"] > r["sensitivity_10hz_as_harmonic"]["db"] + 40  # no notch between harmonics


def test_cli_design_json_and_bad_model_dir(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "model", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{v}.json" for v in VALVE_NAMES)
    proc = subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "design", "--models", str(tmp_path), "--json"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert set(report["valves"]) == set(VALVE_NAMES) and report["q"].startswith("FIR")
    (tmp_path / "intake_rear.json").unlink()
    proc = subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "design", "--models", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "no model file" in proc.stderr
