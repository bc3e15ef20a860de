"""The dashboard in a real headless Chromium (Debian's chromium and chromium-driver, driven with selenium)
in front of test_api's real stack (`ffva emulator --mode lockstep`, `ffva controller` and `ffva api`
processes on 127.0.0.1 with ports of their own): the page loads from the API with nothing from elsewhere,
its traces and history update (the numbers it drew change from one read to the next), a transient
requested through it shows up in /api/v1/transients, refused requests (401, 409, 422) show the API's
own error message on the page, and the preset and speed controls reach the rig. Every wait is bounded."""
from __future__ import annotations

import json
import re
import shutil
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest
from selenium import webdriver
from selenium.common.exceptions import TimeoutException
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import Select, WebDriverWait

from api.rest_client import RigClient
from ffva_service import wire
from ffva_service.rig import VALVE_NAMES
from ffva_service.strategy import PRESETS
from test_api import AUTH, TOKEN, _get_ok, stack, start_api, wait_until  # noqa: F401  (stack: this module's own)

pytestmark = pytest.mark.timeout(300)

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--window-size=1400,1300")
WAIT_S = 30.0  # for anything the page shows after a request or a few engine cycles


def start_chromium(profile: Path, *, logging: dict | None = None, log_output: str | None = None) -> webdriver.Chrome:
    """Debian's headless chromium through its chromedriver, on the profile dir `profile`; where either is
    missing the test fails saying what to run."""
    missing = [path for path in (CHROMIUM, CHROMEDRIVER) if shutil.which(path) is None]
    if missing:
        pytest.fail(f"{', '.join(missing)} missing: the browser tests need Debian's chromium and chromium-driver "
                    "(make test installs them: make browser)")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={profile}"):
        options.add_argument(flag)
    if logging is not None:
        options.set_capability("goog:loggingPrefs", logging)
    return webdriver.Chrome(options=options, service=Service(CHROMEDRIVER, log_output=log_output))


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    directory = tmp_path_factory.mktemp("chromium")
    driver = start_chromium(directory / "profile", logging={"browser": "ALL", "performance": "ALL"},  # performance: CDP Network
                            log_output=str(directory / "driver.log"))
    try:
        driver.set_page_load_timeout(30)
        driver.set_script_timeout(10)
        yield driver
    finally:
        driver.quit()


@pytest.fixture
def http():
    """Raw HTTP: for what the page itself is served, and to replay the page's own requests."""
    with httpx.Client(timeout=10.0) as client:
        yield client


@pytest.fixture
def rig(stack):  # noqa: F811
    """The typed client: what the rig holds, to compare with what the page shows."""
    with RigClient(stack.base, token=TOKEN) as client:
        yield client


@pytest.fixture
def page(browser, stack):  # noqa: F811
    """The dashboard freshly loaded, once it has heard from the controller; at the end, no script error."""
    browser.get(f"{stack.base}/")
    wait(browser, "the rig name from GET /rig", lambda d: d.find_element(By.ID, "rig").text == stack.keys.rig)
    yield browser
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE" and e.get("source") != "network"]
    assert not errors, errors


# ---------------------------------------------------------------------------------------- helpers
def wait(driver, what: str, predicate, timeout_s: float = WAIT_S):
    try:
        return WebDriverWait(driver, timeout_s, poll_frequency=0.1).until(lambda d: predicate(d))
    except TimeoutException:
        shown = driver.find_element(By.ID, "outcome").text if driver.find_elements(By.ID, "outcome") else ""
        pytest.fail(f"timed out after {timeout_s} s waiting for {what} (outcome on the page: {shown!r})")


def text(driver, element_id: str) -> str:
    return driver.find_element(By.ID, element_id).text


def drawn(driver) -> dict:
    """What the page says it drew, per valve: (first-last cycle, points, sum of the measured lift drawn)."""
    return {valve: tuple(values) for valve, *values in driver.execute_script(
        "return [...document.querySelectorAll('canvas.trace')].map(c => "
        "[c.dataset.valve, c.dataset.cycles, c.dataset.points, c.dataset.measuredSum])")}


def network_events(driver) -> list[dict]:
    """The DevTools Network events (method, params) the browser logged since the last call (it drains the log)."""
    events = (json.loads(entry["message"])["message"] for entry in driver.get_log("performance"))
    return [e for e in events if e.get("method", "").startswith("Network.")]


def rows(driver, element_id: str) -> list[list[str]]:
    """A table's body as the page shows it now (read in one go: the page replaces its rows as data come)."""
    return driver.execute_script(
        "return [...document.querySelectorAll(`#${arguments[0]} tbody tr`)].map(tr => "
        "[...tr.children].map(cell => cell.textContent))", element_id)


def table(driver, element_id: str) -> dict[str, list[str]]:
    """A readout table: the valve (its first cell's first word) -> [the first cell, the other cells...]."""
    return {cells[0].split(" ")[0]: cells for cells in rows(driver, element_id)}


def set_field(driver, element_id: str, value) -> None:
    field = driver.find_element(By.ID, element_id)
    field.clear()
    if value != "":
        field.send_keys(str(value))


def fill_transient(driver, kind: str, valves: list[str], value=None, ramp_cycles: int = 0, at_cycle=None) -> None:
    Select(driver.find_element(By.ID, "transient-kind")).select_by_value(kind)
    for box in driver.find_elements(By.CSS_SELECTOR, "#transient-form input[name=valve]"):
        if box.is_selected() != (box.get_attribute("value") in valves):
            box.click()
    if value is not None:
        set_field(driver, "transient-value", value)
    set_field(driver, "transient-ramp", ramp_cycles)
    set_field(driver, "transient-at", "" if at_cycle is None else at_cycle)


def submit(driver, form_id: str, button: str | None = None) -> tuple[str, str, str]:
    """Press the form's (or the named) submit button; the outcome the page shows: (ok | error, HTTP status, text)."""
    before = len(driver.find_elements(By.CSS_SELECTOR, "#outcomes li"))
    selector = f"#{form_id} button[type=submit]" + (f"[value={button}]" if button else "")
    driver.find_element(By.CSS_SELECTOR, selector).click()
    wait(driver, f"the outcome of {form_id}", lambda d: len(d.find_elements(By.CSS_SELECTOR, "#outcomes li")) > before)
    outcome = driver.find_element(By.ID, "outcome")
    return outcome.get_attribute("class"), outcome.get_attribute("data-status"), outcome.text


def api_error(http, stack, method: str, path: str, body: dict, headers=AUTH) -> dict:  # noqa: F811
    """The page's request sent as it is straight to the API: the error it answers (a refused write
    changes nothing)."""
    r = http.request(method, f"{stack.v1}{path}", json=body, headers=headers)
    assert r.status_code >= 400, r.text
    return r.json()["error"]


def transients(rig: RigClient) -> list[dict]:
    listed = rig.transients().model_dump()
    return listed["pending"] + listed["past"]


# ---------------------------------------------------------------------------------------- tests
def test_the_page_loads_from_the_api_with_nothing_from_elsewhere(stack, http, page):  # noqa: F811
    r = http.get(f"{stack.base}/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "default-src 'self'" in r.headers["content-security-policy"]
    linked = re.findall(r'(?:src|href)="([^"]*)"', r.text)
    assert linked and all(not re.match(r"^(\w+:)?//", url) for url in linked), linked  # no CDN, no other host
    for url in linked:
        if not url.startswith("data:"):
            assert http.get(f"{stack.base}/{url}").status_code == 200, url
    assert "/" not in http.get(f"{stack.base}/openapi.json").json()["paths"]

    assert page.title == f"FFVA dashboard: {stack.keys.rig}"
    wait(page, "the presets in the selector", lambda d: [o.get_attribute("value") for o in Select(
        d.find_element(By.ID, "preset")).options] == list(PRESETS))
    assert [c.get_attribute("data-valve") for c in page.find_elements(By.CSS_SELECTOR, "canvas.trace")] == \
        list(VALVE_NAMES)
    wait(page, "the cycle stream", lambda d: text(d, "stream-state") == "live")
    wait(page, "the controller state", lambda d: text(d, "controller-state") == "running")
    assert text(page, "strategy") == "hcci-recompression"
    assert 500 <= float(text(page, "rpm")) <= 3000


def test_the_api_docs_render_offline(stack, http, browser):  # noqa: F811
    """GET /docs in chromium: Swagger UI renders the API's operations, every request the page makes goes
    to the API itself (127.0.0.1, its port: DevTools' Network events), under the dashboard's CSP; no
    ReDoc page."""
    r = http.get(f"{stack.base}/docs")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert r.headers["content-security-policy"] == http.get(f"{stack.base}/").headers["content-security-policy"]
    assert "default-src 'self'" in r.headers["content-security-policy"] and "<script>" not in r.text
    assert http.get(f"{stack.base}/redoc").status_code == 404
    network_events(browser)  # drained: what follows is this page's
    browser.get(f"{stack.base}/docs")
    wait(browser, "the operations rendered", lambda d: len(d.find_elements(By.CSS_SELECTOR, ".opblock")) >= 12)
    shown = {(e.find_element(By.CSS_SELECTOR, ".opblock-summary-method").text,
              e.find_element(By.CSS_SELECTOR, ".opblock-summary-path").get_attribute("data-path"))
             for e in browser.find_elements(By.CSS_SELECTOR, ".opblock")}
    for operation in (("GET", "/api/v1/rig"), ("GET", "/api/v1/traces"), ("PUT", "/api/v1/strategy"),
                      ("POST", "/api/v1/transients"), ("POST", "/api/v1/models/reload")):
        assert operation in shown, sorted(shown)
    requested = [e["params"]["request"]["url"] for e in network_events(browser)
                 if e["method"] == "Network.requestWillBeSent"]
    assert f"{stack.base}/openapi.json" in requested and f"{stack.base}/docs/assets/swagger-ui-bundle.js" in requested
    # over the network only to the API; otherwise only the browser's own (data:, blob:, chrome: of its
    # start page), which leave nothing
    elsewhere = [url for url in requested if (urlsplit(url).hostname, urlsplit(url).port) != ("127.0.0.1", stack.port)
                 if urlsplit(url).scheme not in ("data", "blob", "chrome")]
    assert not elsewhere, elsewhere
    assert sum(urlsplit(url).scheme in ("http", "https", "ws", "wss") for url in requested) >= 4, requested
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert not errors, errors  # a CSP refusal is logged as one


def test_traces_and_history_update(stack, rig, page):  # noqa: F811
    def cycles_drawn(d):
        return [tuple(int(c) for c in v[0].split("-")) if v[0] else None for v in drawn(d).values()]
    wait(page, "two cycles of traces drawn", lambda d: all(c and c[1] > c[0] for c in cycles_drawn(d)))
    first = drawn(page)
    pixels = page.execute_script("return document.querySelector('canvas.trace').toDataURL()")
    readout = table(page, "trace-readout")
    lift = {v: max(e["lift_mm"] for e in events)
            for v, events in rig.strategy().model_dump()["strategy"]["valves"].items()}
    for valve in VALVE_NAMES:
        cycles, points, measured_sum = first[valve]
        c0, c1 = (int(c) for c in cycles.split("-"))
        assert 1 <= c1 - c0 <= 2 and int(points) >= 200 * (c1 - c0 + 1) and float(measured_sum) != 0, first[valve]
        _valve, _mode, peak_desired, peak_measured, max_error = readout[valve]
        assert float(peak_desired) == pytest.approx(lift[valve], abs=1e-3), readout[valve]
        assert abs(float(peak_measured) - lift[valve]) < 2.0, readout[valve]  # drawn from the first cycles on
        assert 0.0 < float(max_error) < 10.0, readout[valve]  # the first cycles learn: up to 2 mm

    def newer(d):
        now = drawn(d)
        return now if all(int(now[v][0].split("-")[1]) > int(first[v][0].split("-")[1]) for v in now) else None

    second = wait(page, "traces of a newer cycle", newer)
    for valve in VALVE_NAMES:
        assert second[valve][2] != first[valve][2], (first[valve], second[valve])  # other data drawn
    assert page.execute_script("return document.querySelector('canvas.trace').toDataURL()") != pixels

    # the per-cycle error history, speed, faults and loop timing, with numbers
    def newest_summary(d):  # "intake_front (cycle N)" with its max |error| (a cycle it did not track: "not valid")
        row = table(d, "cycle-readout").get("intake_front")
        return row[0] if row and row[1] != "not valid" and float(row[1]) > 0 else None
    shown = wait(page, "a cycle summary in the readout", newest_summary)
    wait(page, "a later cycle summary", lambda d: newest_summary(d) not in (None, shown))
    assert float(page.find_element(By.CSS_SELECTOR, "[data-timing='tick_latency_us.median']").text) > 0
    assert float(page.find_element(By.CSS_SELECTOR, "[data-timing='compute_us.p99']").text) > 0
    wait(page, "the emulator's speed schedule", lambda d: text(d, "speed-schedule") != "-")
    # the plant's command shares: a lockstep emulator applies every tick's own command
    shares = wait(page, "the emulator's command shares", lambda d: "commands on time" in text(d, "emulator-state")
                  and text(d, "emulator-state"))
    assert "lockstep" in shares and "commands on time 100.0 %, from the horizon 0.0 %" in shares, shares
    assert "uncovered 0.0 %" in shares, shares
    assert text(page, "faults")


def second_api_zenoh_config(directory, port_base: int):
    """A zenoh config file for a second API on a stack's ports: its own ephemeral loopback port (the API's
    well-known one is taken), connected to the emulator's, the controller's and the first API's."""
    path = directory / "second-api.json5"
    path.write_text(str(wire.zenoh_config("tool", port_base=port_base)))  # the whole config, as JSON
    return path


class Announcements:
    """The cycles announced on an API's /cycles/stream, as (monotonic time heard, cycle), from a thread."""

    def __init__(self, base: str) -> None:
        self.heard: list[tuple[float, int]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._listen, args=(f"{base}/api/v1/cycles/stream",), daemon=True)
        self.thread.start()

    def _listen(self, url: str) -> None:
        with httpx.Client(timeout=httpx.Timeout(10.0, read=30.0)) as client, client.stream("GET", url) as r:
            for line in r.iter_lines():
                if line.startswith("id: "):
                    self.heard.append((time.monotonic(), int(line[4:])))
                if self.stop.is_set():
                    return

    def between(self, t0: float, t1: float) -> list[int]:
        return [cycle for t, cycle in list(self.heard) if t0 < t <= t1]


def test_the_first_view_draws_traces_within_two_cycles(stack, http, browser, tmp_path):  # noqa: F811
    """A freshly started API in front of the running rig has no trace subscription yet (it subscribes
    on the first read): the page opened on it draws the traces of all four valves before two more cycles
    are announced on the stream, counted from just before the browser is sent to the page, and its first
    GET /traces already answered a whole cycle."""
    api, base = start_api(tmp_path, stack.port_base, stack.keys.rig, extra=("--zenoh-config", str(
        second_api_zenoh_config(tmp_path, stack.port_base))))
    try:
        # the new API answers the rig once its zenoh session has found the controller (a single 3 s try
        # failed once in a full run while another test ran beside it)
        wait_until(lambda: _get_ok(f"{base}/api/v1/rig") is not None, 30, "the new API answering GET /rig", [api])
        stream = Announcements(base)
        wait_until(lambda: len(stream.heard) >= 2, 30, "cycles announced by the new API", [api])
        network_events(browser)  # drained: what follows is this page's
        opened = time.monotonic()
        browser.get(f"{base}/")
        drawn_at = wait(browser, f"the first traces drawn ({text(browser, 'trace-drawn')!r})", lambda d: all(
            v[0] and int(v[1]) > 0 for v in drawn(d).values()) and time.monotonic(), timeout_s=WAIT_S)
        announced = stream.between(opened, drawn_at)
        heard = list(stream.heard)
        cycle_s = (heard[-1][0] - heard[0][0]) / max(1, heard[-1][1] - heard[0][1])
        print(f"first view: traces drawn {drawn_at - opened:.2f} s after opening the page, {len(announced)} "
              f"cycles announced meanwhile ({announced}); a cycle took {cycle_s:.2f} s")
        # measured over 10 runs: 1 cycle announced every time, drawn 0.52-0.85 s after opening (cycles 0.43-0.69 s)
        assert len(announced) <= 2, (announced, drawn_at - opened, cycle_s)
        first = drawn(browser)
        newest = int(first["intake_front"][0].split("-")[1])
        assert all(v[0] == first["intake_front"][0] and int(v[1]) >= 200 and float(v[2]) != 0 for v in first.values()), first
        assert heard[0][1] <= newest, (first, heard)  # a cycle of the running rig, not an old one
        # the page's first GET /traces, the one that made the API subscribe, answered a whole cycle already
        answered = [e["params"] for e in network_events(browser) if e["method"] == "Network.responseReceived"
                    and e["params"]["response"]["url"].startswith(f"{base}/api/v1/traces?")]
        assert answered and answered[0]["response"]["status"] == 200, answered[:1]
        body = browser.execute_cdp_cmd("Network.getResponseBody", {"requestId": answered[0]["requestId"]})
        first_read = json.loads(body["body"])["cycles"]
        assert len(first_read) >= 1 and first_read[-1]["cycle"] >= heard[0][1], [c["cycle"] for c in first_read]
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE" and e.get("source") != "network"]
        assert not errors, errors
        stream.stop.set()
    finally:
        api.stop()


def test_a_transient_requested_through_the_page_is_in_the_history(stack, rig, page):  # noqa: F811
    set_field(page, "token", TOKEN)
    fill_transient(page, "lift", ["exhaust_front", "exhaust_rear"], value=3.0)
    state, status, shown = submit(page, "transient-form")
    assert state == "ok", shown
    m = re.fullmatch(r"transient: #(\d+) lift on exhaust_front, exhaust_rear at cycle (\d+)", shown)
    assert m, shown
    ident, cycle = int(m[1]), int(m[2])
    entry = next((t for t in transients(rig) if t["id"] == ident), None)
    assert entry is not None, transients(rig)
    assert (entry["kind"], entry["valves"], entry["value"], entry["cycles"]) == \
        ("lift", ["exhaust_front", "exhaust_rear"], 3.0, [cycle])
    wait(page, "the transient in the page's list", lambda d: any(
        row[:2] == [str(ident), "lift"] for row in rows(d, "transients")))
    wait(page, "the new lift in the traces drawn", lambda d: all(
        float(table(d, "trace-readout")[v][2]) == pytest.approx(3.0) for v in ("exhaust_front", "exhaust_rear")))
    assert page.execute_script("return sessionStorage.getItem('ffva.token')") == TOKEN


def test_refused_requests_show_the_api_error_message(stack, http, rig, page):  # noqa: F811
    before = transients(rig)
    page.find_element(By.ID, "token-forget").click()
    assert page.execute_script("return sessionStorage.getItem('ffva.token')") is None
    body = {"kind": "lift", "valves": ["intake_front"], "value": 3.0, "ramp_cycles": 0}

    fill_transient(page, "lift", ["intake_front"], value=3.0)
    state, status, shown = submit(page, "transient-form")
    expected = api_error(http, stack, "POST", "/transients", body, headers={})
    assert (state, status) == ("error", "401") and f"401 unauthorized: {expected['message']}" in shown, shown

    set_field(page, "token", "wrong-" + TOKEN)
    state, status, shown = submit(page, "transient-form")
    assert (state, status) == ("error", "401") and "invalid token" in shown and TOKEN not in shown, shown

    set_field(page, "token", TOKEN)
    fill_transient(page, "lift", ["intake_front"], value=12.0)  # beyond 3 m/s and 2000 m/s^2 on a 4.1 ms ramp
    state, status, shown = submit(page, "transient-form")
    expected = api_error(http, stack, "POST", "/transients", {**body, "value": 12.0})
    assert (state, status) == ("error", "422") and "422 invalid: " in shown, shown
    assert {v["limit"] for v in expected["violations"]} >= {"velocity", "acceleration"}
    for violation in expected["violations"]:
        assert violation["message"] in shown, (violation, shown)

    fill_transient(page, "lift", ["intake_front"], value=40.0)  # past the actuator's travel: the API's own check
    state, status, shown = submit(page, "transient-form")
    expected = api_error(http, stack, "POST", "/transients", {**body, "value": 40.0})
    assert (state, status) == ("error", "422") and f"422 validation: {expected['message']}" in shown, shown
    assert transients(rig) == before  # refused: nothing changed

    far = rig.rig().cycle + 100_000
    fill_transient(page, "phase", ["intake_rear"], value=10.0, at_cycle=far)
    state, status, shown = submit(page, "transient-form")
    assert state == "ok", shown
    state, status, shown = submit(page, "transient-form")  # intake_rear has one pending now
    assert (state, status) == ("error", "409") and "409 conflict: " in shown and "intake_rear" in shown, shown


def test_preset_and_speed_controls_reach_the_rig(stack, http, rig, page):  # noqa: F811
    set_field(page, "token", TOKEN)
    Select(page.find_element(By.ID, "preset")).select_by_value("si-eivc")
    state, status, shown = submit(page, "preset-form")
    assert state == "ok" and re.fullmatch(r"strategy: si-eivc from cycle \d+", shown), shown
    wait(page, "si-eivc in force", lambda d: rig.rig().strategy.name == "si-eivc")
    wait(page, "si-eivc on the page", lambda d: text(d, "strategy").startswith("si-eivc"))

    set_field(page, "speed-rpm", 1200)
    state, status, shown = submit(page, "speed-form", "rpm")
    assert (state, shown) == ("ok", "engine speed: schedule 1:1200"), shown
    assert rig.emulator().speed.breakpoints == [[1.0, 1200.0]]
    wait(page, "the new speed on the page", lambda d: abs(float(text(d, "rpm")) - 1200) < 50)

    set_field(page, "speed-breakpoints", "100:1000, 50:1500")
    state, status, shown = submit(page, "speed-form", "breakpoints")
    expected = api_error(http, stack, "PUT", "/emulator/speed", {"breakpoints": [[100, 1000], [50, 1500]]})
    assert (state, status) == ("error", "422") and expected["message"] in shown, shown
    assert rig.emulator().speed.breakpoints == [[1.0, 1200.0]]


def test_a_recording_armed_on_the_page_is_listed_and_its_link_downloads_the_file(stack, http, rig, page):  # noqa: F811
    set_field(page, "token", TOKEN)
    Select(page.find_element(By.ID, "recording-start")).select_by_value("now")
    set_field(page, "recording-post", "0.2")
    state, status, shown = submit(page, "recording-form")
    m = re.fullmatch(r"recording: #(\d+) armed, waiting for now", shown)
    assert state == "ok" and status == "200" and m, shown
    ident = m[1]
    wait(page, "the recording done in the page's list", lambda d: any(
        row[0] == ident and row[2] == "done" and row[3].endswith("MB") for row in rows(d, "recordings")))
    href = page.execute_script(
        "return document.querySelector(`#recordings tr[data-id='${arguments[0]}'] a`).href", ident)
    assert href == f"{stack.v1}/recordings/{ident}/file?take=1"
    r = http.get(href)
    assert r.status_code == 200 and r.content[:8] == b"MDF     "
    entry = rig.recording(int(ident)).model_dump()
    assert entry["takes"][0]["ticks"] == 2000 and entry["takes"][0]["bytes"] == len(r.content)
    # a refused arm shows the API's reason: pre-trigger with a start "now"
    set_field(page, "recording-pre", "0.5")
    state, status, shown = submit(page, "recording-form")
    assert state == "error" and status == "422" and "a take started 'now' has no pre-trigger" in shown, shown
