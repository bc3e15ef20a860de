"""`ffva report`: run once as a process; its PNGs are real images, its page opens offline and
references each of them, and the table's numbers, parsed back, are this build's and within the
paper's bounds."""
from __future__ import annotations

import re
import struct
import subprocess
import sys
from html.parser import HTMLParser

import numpy as np
import pytest

from conftest import REPO_ROOT
from ffva_service.tools.cycle_figures import worst
from ffva_service.tools.report import FIGURES, harmonic_truncation_error_mm, harmonics_needed
from ffva_service.tools.scenarios import builtin_scenarios
from ffva_service.tools.simulate import load_scenario, run

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
STALE = "stale page from an earlier report"


def ffva(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", *args], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=timeout)


class Page(HTMLParser):
    """The page's table rows with a data-key (cell texts and the data-value), image sources, scripts
    and every other data-key element."""

    def __init__(self):
        super().__init__()
        self.rows, self.images, self.scripts, self.links, self.values = {}, [], 0, [], {}
        self._row = None
        self._cell = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "tr" and "data-key" in a:
            self._row = {"cells": [], "value": None}
            self.rows[a["data-key"]] = self._row
        elif tag == "td" and self._row is not None:
            self._cell = []
            if "data-value" in a:
                self._row["value"] = float(a["data-value"])
        elif tag == "img":
            self.images.append(a.get("src", ""))
        elif tag == "script":
            self.scripts += 1
        elif tag in ("link", "a") and "href" in a:
            self.links.append(a["href"])
        elif "data-key" in a and "data-value" in a:
            self.values[a["data-key"]] = float(a["data-value"])

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)

    def handle_endtag(self, tag):
        if tag == "td" and self._cell is not None:
            self._row["cells"].append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr":
            self._row = None


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    (out / "index.html").write_text(STALE)  # a previous report's files are overwritten
    (out / "fig05_frequency_response.png").write_bytes(b"not a png")
    proc = ffva("report", "--out", str(out), timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    page = Page()
    text = (out / "index.html").read_text(encoding="utf-8")
    page.feed(text)
    return {"out": out, "proc": proc, "html": text, "page": page}


def row(report, key):
    r = report["page"].rows.get(key)
    assert r is not None, f"no table row {key}"
    return r


def value(report, key) -> float:
    v = row(report, key)["value"]
    assert v is not None and np.isfinite(v), f"row {key} has no number"
    return v


def test_progress_on_stderr_and_the_table_on_stdout(report):
    proc = report["proc"]
    steps = re.findall(r"^ffva report: \[(\d+)/(\d+)\] ", proc.stderr, re.M)
    assert len(steps) >= 3 + len(builtin_scenarios())
    assert [int(n) for n, _ in steps] == list(range(1, len(steps) + 1))
    assert {int(total) for _, total in steps} == {len(steps)}
    for file in FIGURES:
        assert f"drawing {file}" in proc.stderr
    last = proc.stdout.strip().splitlines()[-1]
    m = re.fullmatch(r"wrote (.+index\.html) and (\d+) figures in (\d+) s", last)
    assert m, last
    assert int(m.group(2)) == len(FIGURES)
    assert "lift step 5.5 -> 3 mm" in proc.stdout


def test_every_figure_is_a_real_png_of_sensible_size(report):
    from PIL import Image  # pillow comes with matplotlib

    for file in FIGURES:
        path = report["out"] / file
        data = path.read_bytes()
        assert data[:8] == PNG_SIGNATURE, file  # the stale fig05 was overwritten
        assert data[12:16] == b"IHDR"
        width, height = struct.unpack(">II", data[16:24])
        assert 800 <= width <= 2000 and 400 <= height <= 2000, (file, width, height)
        assert 20_000 < len(data) < 2_000_000, (file, len(data))
        with Image.open(path) as image:
            image.load()
            pixels = np.asarray(image.convert("L"))
        assert pixels.shape == (height, width)
        drawn = np.mean(pixels < 250)  # not a blank canvas: axes, lines and text cover part of it
        assert 0.02 < drawn < 0.8, (file, drawn)


def test_page_references_each_figure_and_opens_offline(report):
    page, html = report["page"], report["html"]
    assert STALE not in html
    assert html.startswith("<!DOCTYPE html>")
    assert sorted(page.images) == sorted(FIGURES)  # relative file names, each once
    for src in page.images:
        assert (report["out"] / src).is_file()
    assert page.scripts == 0
    assert not [h for h in page.links if re.match(r"(https?:)?//", h)]
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", html)
    for name in builtin_scenarios():
        assert f"<summary>{name}</summary>" in html  # the per-cycle tables


def test_table_numbers_are_within_the_papers_bounds(report):
    assert value(report, "steady_max_error_mm") <= 0.05
    assert value(report, "steady_max_error_mm") >= 0.01  # LVDT noise alone puts the max near 0.02
    assert value(report, "lift_step_cycle_error_mm") <= 0.6
    assert value(report, "lift_step_cycle_error_mm") > value(report, "lift_step_settled_error_mm")
    assert value(report, "lift_step_settled_error_mm") <= 0.05
    assert value(report, "duration_step_error_mm") <= 0.2
    assert value(report, "phase_step_error_mm") <= 0.3
    assert value(report, "speed_transient_error_mm") <= 0.1
    assert value(report, "speed_transient_close_error_deg") <= 1.0
    assert value(report, "mode_switch_third_cycle_error_mm") <= 0.3
    assert value(report, "mode_switch_return_error_mm") <= 0.1
    assert -200 < value(report, "sensitivity_10hz_db") < -60  # the paper: -75 dB
    for plant in ("nominal", "slower", "faster"):
        assert 0 < value(report, f"robust_margin_{plant}") < 1
    assert value(report, "robust_margin_nominal") > value(report, "robust_margin_faster")
    assert value(report, "model_mismatch_db") < 1.0  # issue 5: within 1 dB and 10 deg up to 200 Hz
    assert value(report, "model_mismatch_deg") < 10.0
    assert 0.015 < value(report, "lvdt_noise_band_mm") < 0.025  # sigma 0.005 mm: the paper's 0.02 mm band
    assert -3.5 < value(report, "servo_valve_400hz_db") < -2.5
    assert -100 < value(report, "servo_valve_400hz_deg") < -80
    # the 4.1 ms ramps need far more than the paper's 10 harmonics
    assert 0.05 < value(report, "harmonics_10_error_mm") < 4.0
    assert 10 < value(report, "harmonics_for_bound") <= 100
    assert report["page"].values["trace_mismatch_mm"] == 0.0  # the traced runs are simulate.run's


def test_every_bound_row_says_met_and_shows_its_number(report):
    rows = report["page"].rows
    assert len(rows) >= 18
    for key, r in rows.items():
        figure, quantity, paper, held_to, shown, verdict = r["cells"]
        assert figure and quantity and paper, key
        assert verdict == ("-" if held_to == "-" else "met"), (key, verdict)
        number = float(re.match(r"-?[\d.]+(e-?\d+)?", shown).group(0))
        v = r["value"]
        if key == "sensitivity_10hz_db":
            assert number == pytest.approx(10 ** (v / 20), rel=1e-2)
        else:
            assert number == pytest.approx(v, rel=0.05, abs=1e-3), (key, shown, v)


def test_the_first_cycle_table_has_every_transient_within_its_goal_with_the_twin(report):
    """The first cycle of each change, without and with the twin, per plant (measured: without 0.06-1.08 mm,
    with 0.020-0.044 nominal and 0.021-0.056 off-nominal)."""
    from ffva_service.tools.report import FIRST_CYCLE_GOAL_MM, first_cycle_cases

    cases = list(first_cycle_cases())
    assert len(cases) == 6 and {"mode-switch", "lift-step", "two-event-switch"} <= set(cases)
    table = {m.group(1): [float(x) for x in re.findall(r'data-value="([^"]+)"', m.group(2))]
             for m in re.finditer(r'<tr data-case="([^"]+)">(.*?)</tr>', report["html"])}
    assert sorted(table) == sorted(cases)
    for case in cases:
        cells = table[case]
        assert len(cells) == 2 * len(FIRST_CYCLE_GOAL_MM), (case, cells)
        for (without, with_twin), goal in zip(zip(cells[::2], cells[1::2]), FIRST_CYCLE_GOAL_MM.values()):
            assert with_twin <= goal < without or with_twin < without <= goal, (case, without, with_twin, goal)
    # every cycle from the one before the first change on, with the twin (measured: at most 0.034 mm
    # nominal, 0.052 off-nominal)
    per_cycle = {m.group(1): [[float(x) for x in re.findall(r"<td>([\d.]+|nan)</td>", r)][1:]
                              for r in re.findall(r"<tr><td>\d+</td>.*?</tr>", m.group(2))]
                 for m in re.finditer(r"<details><summary>([\w-]+) \(changes at cycle [^)]*\)</summary>(.*?)</details>",
                                      report["html"], re.S)}
    assert sorted(per_cycle) == sorted(cases)
    for case, rows in per_cycle.items():
        assert len(rows) >= 6 and all(len(r) == 6 for r in rows), (case, rows)
        worst_with = [max(r[i] for r in rows) for i in (1, 3, 5)]
        assert all(w <= goal for w, goal in zip(worst_with, FIRST_CYCLE_GOAL_MM.values())), (case, worst_with)
    out = run(load_scenario("lift-step"), twin=True)
    first = worst(next(r for r in out["cycles"] if r["cycle"] == out["changes"][0]["cycle"]))
    assert table["lift-step"][1] == first  # the nominal plant's, with the twin


def test_the_lift_step_number_is_simulate_runs(report):
    out = run(load_scenario("lift-step"))
    step_cycle = out["changes"][0]["cycle"]
    expected = worst(next(r for r in out["cycles"] if r["cycle"] == step_cycle))
    assert value(report, "lift_step_cycle_error_mm") == expected


def test_harmonic_truncation_of_a_known_profile():
    n = 1200
    t = np.arange(n) / n
    profile = 1.0 + 2.0 * np.cos(2 * np.pi * t) + 0.5 * np.sin(2 * np.pi * 3 * t) + 0.01 * np.cos(2 * np.pi * 7 * t)
    err = harmonic_truncation_error_mm(profile, 10)
    left = 0.5 * np.sin(2 * np.pi * 3 * t) + 0.01 * np.cos(2 * np.pi * 7 * t)  # harmonics 3 and 7
    assert err[0] == pytest.approx(np.max(np.abs(left)), rel=1e-9)
    assert 0.5 < err[0] < 0.51
    assert err[1] == pytest.approx(err[0])
    assert err[2] == pytest.approx(0.01, abs=1e-9)  # only the 7th left
    assert np.all(err[6:] < 1e-12)
    assert harmonics_needed({"a": err}, 0.05) == 3
    assert harmonics_needed({"a": err}, 1e-3) == 7
    assert harmonics_needed({"a": err, "b": np.full(10, 1.0)}, 0.05) == 0  # never within


def test_refuses_a_file_as_out_dir(tmp_path):
    path = tmp_path / "report.txt"
    path.write_text("keep me")
    proc = ffva("report", "--out", str(path))
    assert proc.returncode == 2
    assert f"ffva report: --out {path} is a file, not a directory" in proc.stderr
    assert proc.stdout == ""
    assert path.read_text() == "keep me"
    proc = ffva("report", "--out", str(path / "inside"))
    assert proc.returncode == 2
    assert f"ffva report: cannot create {path / 'inside'}" in proc.stderr


def test_argument_errors_exit_2():
    proc = ffva("report", "--bogus")
    assert proc.returncode == 2 and "unrecognized arguments: --bogus" in proc.stderr
    proc = ffva("report", "--out")
    assert proc.returncode == 2 and "argument --out: expected one argument" in proc.stderr
    proc = ffva("report", "--help")
    assert proc.returncode == 0
    assert "--out DIR" in proc.stdout and "index.html" in proc.stdout and "default ./report" in proc.stdout
