/* FFVA dashboard: a thin page over the API's own REST endpoints (same origin, no libraries).
 *
 * Reads: GET rig (state, faults, loop timing; every second), emulator (every 2 s), transients (every 2 s),
 * presets (once), cycles?last=N and then the cycles/stream server-sent events (per-cycle summaries: the
 * error and speed history), traces (per-tick desired and measured lift with the control mode, fetched
 * at once and when a new cycle is announced). Writes: PUT strategy, POST transients, PUT emulator/speed, with the
 * bearer token from the token field (kept in sessionStorage). A refused write shows the API's error
 * message (and its violations) in #outcome. API data is put on the page as text only.
 */
"use strict";

(() => {
  const API = new URL("api/v1/", document.baseURI);
  const VALVES = ["intake_front", "intake_rear", "exhaust_front", "exhaust_rear"];
  const VALVE_COLORS = ["#2a6fdb", "#7b3fc4", "#c2410c", "#0f766e"];
  const MODE_COLORS = ["#c8ccd2", "#4f9de0", "#58b368", "#e3a33b"]; // seat, opening, lift, closing
  const TRACE_CYCLES = 3;
  const TRACE_POINTS = 360; // per cycle
  const HISTORY_CYCLES = 120;
  const ERROR_BOUND_MM = 0.05;
  const TOKEN_KEY = "ffva.token";

  const $ = (id) => document.getElementById(id);
  const view = { summaries: [], traces: [], rig: null, emulator: null, transients: { pending: [], past: [] } };

  // ------------------------------------------------------------------------------------ REST
  class Refusal extends Error {
    constructor(status, code, message, violations) {
      super(message);
      this.status = status;
      this.code = code;
      this.violations = violations || [];
    }
  }

  async function call(method, path, body) {
    const headers = { Accept: "application/json" };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    const token = $("token").value.trim();
    if (method !== "GET" && token) headers.Authorization = `Bearer ${token}`;
    let response;
    try {
      response = await fetch(new URL(path, API), {
        method, headers, cache: "no-store", body: body === undefined ? undefined : JSON.stringify(body),
      });
    } catch (e) {
      throw new Refusal(0, "network", `no answer from the API (${e.message})`, []);
    }
    const isJson = (response.headers.get("content-type") || "").includes("application/json");
    const data = isJson ? await response.json().catch(() => null) : null;
    if (!response.ok) {
      const error = data && data.error ? data.error
        : { code: String(response.status), message: response.statusText || "request failed", violations: [] };
      throw new Refusal(response.status, error.code, error.message, error.violations);
    }
    return data;
  }

  async function write(what, method, path, body, describe) {
    try {
      const data = await call(method, path, body);
      report(true, `${what}: ${describe(data)}`);
      refreshRig();
      refreshTransients();
      refreshEmulator();
    } catch (e) {
      if (!(e instanceof Refusal)) throw e;
      const status = e.status ? `${e.status} ` : "";
      report(false, `${what} refused: ${status}${e.code}: ${e.message}`, e.violations, e.status);
    }
  }

  function report(ok, text, violations = [], status = 200) {
    const out = $("outcome");
    out.className = ok ? "ok" : "error";
    out.dataset.status = String(status);
    out.replaceChildren(document.createTextNode(text));
    const details = violations.map((v) => v.message).filter((m) => m && !text.includes(m));
    if (details.length) {
      const list = document.createElement("ul");
      for (const m of details) list.append(element("li", m));
      out.append(list);
    }
    out.scrollIntoView({ block: "nearest" });
    const entry = element("li", `${new Date().toLocaleTimeString()} ${text}`);
    entry.className = ok ? "ok" : "error";
    $("outcomes").prepend(entry);
    while ($("outcomes").children.length > 20) $("outcomes").lastChild.remove();
  }

  // ------------------------------------------------------------------------------------ helpers
  function element(tag, text) {
    const e = document.createElement(tag);
    if (text !== undefined) e.textContent = text;
    return e;
  }

  function fmt(x, digits) {
    return x === null || x === undefined || !Number.isFinite(Number(x)) ? "-" : Number(x).toFixed(digits);
  }

  function ordinal(n) {
    const suffix = n % 100 >= 11 && n % 100 <= 13 ? "th" : ({ 1: "st", 2: "nd", 3: "rd" }[n % 10] || "th");
    return `${n}${suffix}`;
  }

  function numberOrUndefined(text) {
    return text.trim() === "" ? undefined : Number(text);
  }

  function every(ms, job) { // ms: a number, or a function giving the next pause
    const run = async () => {
      try {
        await job();
      } finally {
        setTimeout(run, typeof ms === "function" ? ms() : ms);
      }
    };
    run();
  }

  function fill(tbody, rows) {
    tbody.replaceChildren(...rows.map((cells) => {
      const tr = document.createElement("tr");
      cells.forEach((c, i) => tr.append(element(i === 0 ? "th" : "td", String(c))));
      return tr;
    }));
  }

  function formatSchedule(speed) {
    const points = speed && speed.breakpoints;
    if (!Array.isArray(points) || !points.length) return "-";
    return points.map(([c, r]) => `${fmt(c, 0)}:${fmt(r, 0)}`).join(", ");
  }

  function parseBreakpoints(text) {
    const t = text.trim();
    if (!t) return null;
    if (t.startsWith("[")) {
      try {
        return JSON.parse(t);
      } catch (e) {
        return null;
      }
    }
    const points = [];
    for (const pair of t.split(/[,;\n]+/)) {
      const m = pair.match(/^\s*([-+0-9.eE]+)\s*[:\s]\s*([-+0-9.eE]+)\s*$/);
      if (!m) return null;
      points.push([Number(m[1]), Number(m[2])]);
    }
    return points;
  }

  function surface(canvas) {
    const ratio = window.devicePixelRatio || 1;
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== Math.round(w * ratio) || canvas.height !== Math.round(h * ratio)) {
      canvas.width = Math.round(w * ratio);
      canvas.height = Math.round(h * ratio);
    }
    const g = canvas.getContext("2d");
    g.setTransform(ratio, 0, 0, ratio, 0, 0);
    g.clearRect(0, 0, w, h);
    g.font = "11px system-ui, sans-serif";
    g.lineJoin = "round";
    return { g, w, h };
  }

  function label(g, text, x, y, align = "left", color = "#5d6875") {
    g.fillStyle = color;
    g.textAlign = align;
    g.fillText(text, x, y);
  }

  // ------------------------------------------------------------------------------------ reads
  async function refreshRig() {
    try {
      view.rig = await call("GET", "rig");
    } catch (e) {
      $("controller-state").textContent = `unavailable (${e.message})`;
      return;
    }
    const rig = view.rig;
    $("rig").textContent = rig.rig;
    document.title = `FFVA dashboard: ${rig.rig}`;
    $("controller-state").textContent = rig.state || "-";
    $("cycle").textContent = rig.cycle ?? "-";
    $("rpm").textContent = fmt(rig.rpm, 0);
    const pending = (rig.pending || []).map((p) => `${p.strategy.name || "custom"} at ${p.cycle}`);
    $("strategy").textContent = (rig.strategy ? rig.strategy.name || "custom" : "-")
      + (pending.length ? ` (then ${pending.join(", ")})` : "");
    for (const cell of document.querySelectorAll("[data-timing]")) {
      const [what, stat] = cell.dataset.timing.split(".");
      cell.textContent = fmt(rig.timing && rig.timing[what] && rig.timing[what][stat], 1);
    }
    $("tick-rate").textContent = fmt(rig.tick_rate_hz, 0);
    if ($("preset").dataset.chosen !== "yes" && rig.strategy && rig.strategy.name) {
      $("preset").value = rig.strategy.name;
    }
    showFaults();
    drawTraceReadout();
  }

  async function refreshEmulator() {
    try {
      view.emulator = await call("GET", "emulator");
    } catch (e) {
      view.emulator = null;
      $("emulator-state").textContent = `not reachable (${e.message})`;
      showFaults();
      return;
    }
    const em = view.emulator;
    $("emulator-state").textContent = `${em.mode || "-"}, ${fmt(em.tick_rate_hz, 0)} Hz, ${horizonShares(em)}, `
      + `watchdog ${em.watchdog_active ? "ACTIVE" : "idle"} (trips ${em.watchdog_trips ?? "-"})`;
    $("speed-schedule").textContent = formatSchedule(em.speed);
    for (const cell of document.querySelectorAll("[data-rtt]")) {
      cell.textContent = fmt(em.command_rtt_us && em.command_rtt_us[cell.dataset.rtt], 1);
    }
    showFaults();
  }

  // the ticks so far: their own command on time, a horizon's prediction played, or nothing (held)
  function horizonShares(em) {
    const h = em.command_horizon;
    const total = h ? h.on_time + h.from_horizon + h.uncovered : 0;
    if (!total) return `deadline misses ${em.deadline_misses ?? "-"}`;
    const pct = (n) => `${fmt(100 * n / total, n && n < total / 1000 ? 3 : 1)} %`;
    return `commands on time ${pct(h.on_time)}, from the horizon ${pct(h.from_horizon)} `
      + `(age p99 ${h.age_ticks.p99} ticks), uncovered ${pct(h.uncovered)}`;
  }

  function showFaults() {
    const faults = new Set([...(view.rig ? view.rig.faults || [] : []),
                            ...(view.emulator ? (view.emulator.faults || []).map((f) => `plant: ${f}`) : [])]);
    const last = view.summaries[view.summaries.length - 1];
    for (const f of last ? last.faults || [] : []) faults.add(`cycle ${last.cycle}: ${f}`);
    const out = $("faults");
    if (!faults.size) {
      const none = element("span", "none");
      none.className = "none";
      out.replaceChildren(none);
      return;
    }
    out.replaceChildren(...[...faults].map((f) => {
      const badge = element("span", f);
      badge.className = "fault";
      return badge;
    }));
  }

  async function refreshTransients() {
    try {
      view.transients = await call("GET", "transients");
    } catch (e) {
      return;
    }
    const rows = [...view.transients.pending, ...[...view.transients.past].reverse()].slice(0, 12);
    fill($("transients").tBodies[0], rows.map((t) => [
      t.id, t.kind, (t.valves || []).join(", "),
      t.value ?? (typeof t.strategy === "string" ? t.strategy : t.strategy && t.strategy.name) ?? "-",
      t.cycles && t.cycles.length ? `${t.cycles[0]}${t.cycles.length > 1 ? "-" + t.cycles[t.cycles.length - 1] : ""}` : "-",
      t.state || "-",
    ]));
    drawErrorHistory();
  }

  async function refreshRecordings() {
    let listing;
    try {
      listing = await call("GET", "recordings");
    } catch (e) {
      return;
    }
    const tbody = $("recordings").tBodies[0];
    const rows = [...listing.recordings].reverse().slice(0, 8).map((r) => {
      const tr = document.createElement("tr");
      tr.dataset.id = String(r.id);
      tr.dataset.state = r.state;
      const size = r.takes.reduce((n, t) => n + t.bytes, 0);
      const state = r.state === "recording" ? `recording ${r.take_s.toFixed(2)} s` : r.state;
      tr.append(element("th", String(r.id)), element("td", r.spec.start.on), element("td", state),
                element("td", size ? `${(size / 1e6).toFixed(2)} MB` : "-"));
      const cell = document.createElement("td");
      for (const t of r.takes.filter((t) => t.state === "written")) {
        const link = document.createElement("a");
        link.href = new URL(`recordings/${r.id}/file?take=${t.take}`, API).href;
        link.textContent = r.takes.length > 1 ? `take ${t.take}` : "download";
        link.download = t.file;
        cell.append(link, " ");
      }
      if (r.state === "armed" && r.spec.start.on === "manual") {
        const button = element("button", "trigger");
        button.type = "button";
        button.addEventListener("click", () => write("recording", "POST", `recordings/${r.id}/trigger`, undefined,
                                                     (d) => `#${d.id} triggered`).then(refreshRecordings));
        cell.append(button);
      }
      if (r.state === "armed" || r.state === "recording") {
        const button = element("button", "stop");
        button.type = "button";
        button.addEventListener("click", () => write("recording", "POST", `recordings/${r.id}/stop`, undefined,
                                                     (d) => `#${d.id} ${d.state}`).then(refreshRecordings));
        cell.append(button);
      }
      tr.append(cell);
      return tr;
    });
    tbody.replaceChildren(...rows);
  }

  async function loadPresets() {
    const presets = await call("GET", "presets");
    for (const select of [$("preset"), $("transient-preset")]) {
      select.replaceChildren(...presets.map((p) => {
        const option = element("option", p.name);
        option.value = p.name;
        return option;
      }));
    }
    if (view.rig && view.rig.strategy && view.rig.strategy.name) $("preset").value = view.rig.strategy.name;
  }

  // ------------------------------------------------------------------------------------ cycles
  function addSummary(summary) {
    const list = view.summaries;
    const last = list.length ? list[list.length - 1].cycle : null;
    if (last !== null && summary.cycle <= last) {
      if (summary.cycle >= last - 2) return; // already have it
      list.length = 0; // the controller restarted: its cycles count from 1 again
    }
    list.push(summary);
    if (list.length > HISTORY_CYCLES) list.splice(0, list.length - HISTORY_CYCLES);
    drawHistory();
    fetchTraces();
  }

  async function loadHistory() {
    try {
      const data = await call("GET", `cycles?last=${HISTORY_CYCLES}`);
      for (const s of data.cycles) addSummary(s);
    } catch (e) {
      // the stream fills the history anyway
    }
  }

  function openStream() {
    const source = new EventSource(new URL("cycles/stream", API));
    source.addEventListener("open", () => { $("stream-state").textContent = "live"; });
    source.addEventListener("error", () => {
      if (source.readyState === EventSource.CLOSED) {
        $("stream-state").textContent = "closed; retrying";
        setTimeout(openStream, 5000);
      } else {
        $("stream-state").textContent = "reconnecting";
      }
    });
    source.addEventListener("summary", (event) => addSummary(JSON.parse(event.data)));
  }

  function drawHistory() {
    drawErrorHistory();
    drawSpeedHistory();
    const last = view.summaries[view.summaries.length - 1];
    if (!last) return;
    fill($("cycle-readout").tBodies[0], VALVES.map((v) => {
      const f = (last.valves || {})[v] || {};
      if (f.valid === false) return [`${v} (cycle ${last.cycle})`, "not valid", "-", "-", "-", "-", "-"];
      return [`${v} (cycle ${last.cycle})`, fmt(f.max_abs_error_mm, 3), fmt(f.rms_error_mm, 3), fmt(f.peak_lift_mm, 3),
              fmt(f.open_error_deg, 2), fmt(f.close_error_deg, 2), fmt(f.seat_velocity_m_s, 2)];
    }));
    showFaults();
  }

  function historyFrame(canvas) {
    const s = surface(canvas);
    const list = view.summaries;
    const first = list.length ? list[0].cycle : 0;
    const lastCycle = list.length ? list[list.length - 1].cycle : 1;
    const left = 46, right = s.w - 8, top = 8, bottom = s.h - 18;
    const x = (c) => left + (right - left) * (lastCycle === first ? 1 : (c - first) / (lastCycle - first));
    s.g.strokeStyle = "#d5dae0";
    s.g.strokeRect(left, top, right - left, bottom - top);
    const step = Math.max(1, Math.ceil((lastCycle - first) / 8 / 10) * 10);
    for (let c = Math.ceil(first / step) * step; c <= lastCycle; c += step) label(s.g, String(c), x(c), s.h - 4, "center");
    return { ...s, list, first, lastCycle, left, right, top, bottom, x };
  }

  function drawErrorHistory() {
    const f = historyFrame($("error-history"));
    const { g, list, left, right, top, bottom, x } = f;
    let worst = 0;
    for (const s of list) for (const v of VALVES) worst = Math.max(worst, (s.valves[v] || {}).max_abs_error_mm || 0);
    const lo = -3, hi = Math.max(-1, Math.ceil(Math.log10(Math.max(worst, 1e-3))));
    const y = (mm) => bottom - (bottom - top) * (Math.log10(Math.min(Math.max(mm, 10 ** lo), 10 ** hi)) - lo) / (hi - lo);
    for (let d = lo; d <= hi; d++) {
      g.strokeStyle = "#eef0f3";
      g.beginPath(); g.moveTo(left, y(10 ** d)); g.lineTo(right, y(10 ** d)); g.stroke();
      label(g, String(10 ** d >= 1 ? 10 ** d : (10 ** d).toFixed(-d)), left - 4, y(10 ** d) + 4, "right");
    }
    g.strokeStyle = "#b3261e";
    g.setLineDash([5, 4]);
    g.beginPath(); g.moveTo(left, y(ERROR_BOUND_MM)); g.lineTo(right, y(ERROR_BOUND_MM)); g.stroke();
    g.setLineDash([]);
    for (const t of [...view.transients.pending, ...view.transients.past]) {
      const c = t.cycles && t.cycles[0];
      if (!(c >= f.first && c <= f.lastCycle)) continue;
      g.strokeStyle = "#9aa3ad";
      g.beginPath(); g.moveTo(x(c), top); g.lineTo(x(c), bottom); g.stroke();
      label(g, `#${t.id} ${t.kind}`, x(c) + 3, top + 11);
    }
    VALVES.forEach((v, i) => {
      g.strokeStyle = VALVE_COLORS[i];
      g.lineWidth = 1.5;
      g.beginPath();
      let pen = false;
      for (const s of list) {
        const e = (s.valves[v] || {}).max_abs_error_mm;
        if (!Number.isFinite(e)) { pen = false; continue; }
        if (pen) g.lineTo(x(s.cycle), y(e)); else g.moveTo(x(s.cycle), y(e));
        pen = true;
      }
      g.stroke();
      g.lineWidth = 1;
      label(g, v, right - 4, top + 12 + 12 * i, "right", VALVE_COLORS[i]);
    });
  }

  function drawSpeedHistory() {
    const f = historyFrame($("speed-history"));
    const { g, list, left, right, top, bottom, x } = f;
    const rpms = list.map((s) => s.rpm_mean).filter(Number.isFinite);
    if (!rpms.length) return;
    const lo = Math.floor((Math.min(...rpms) - 20) / 100) * 100, hi = Math.ceil((Math.max(...rpms) + 20) / 100) * 100;
    const y = (r) => bottom - (bottom - top) * (r - lo) / (hi - lo);
    for (const r of [lo, (lo + hi) / 2, hi]) label(g, fmt(r, 0), left - 4, y(r) + 4, "right");
    g.strokeStyle = "#1d232b";
    g.lineWidth = 1.5;
    g.beginPath();
    list.forEach((s, i) => (i ? g.lineTo(x(s.cycle), y(s.rpm_mean)) : g.moveTo(x(s.cycle), y(s.rpm_mean))));
    g.stroke();
    g.lineWidth = 1;
  }

  // ------------------------------------------------------------------------------------ traces
  let tracesBusy = false;
  let tracesAsked = 0;

  async function fetchTraces() {
    if (tracesBusy || performance.now() - tracesAsked < 250) return;
    tracesBusy = true;
    tracesAsked = performance.now();
    try {
      const data = await call("GET", `traces?last=${TRACE_CYCLES}&points=${TRACE_POINTS}`);
      const newest = (cycles) => (cycles.length ? cycles[cycles.length - 1].cycle : null);
      if (data.cycles.length && newest(data.cycles) !== newest(view.traces)) {
        view.traces = data.cycles;
        drawTraces();
      }
    } catch (e) {
      $("trace-drawn").textContent = `traces: ${e.message}`;
    } finally {
      tracesBusy = false;
    }
  }

  function drawTraces() {
    const cycles = view.traces;
    const c0 = cycles[0].cycle, cN = cycles[cycles.length - 1].cycle;
    const span = (cN - c0 + 1) * 720;
    for (const canvas of document.querySelectorAll("canvas.trace")) {
      const valve = canvas.dataset.valve;
      const color = VALVE_COLORS[VALVES.indexOf(valve)];
      const { g, w, h } = surface(canvas);
      const left = 34, right = w - 6, top = 14, bottom = h - 26, strip = 7;
      let lo = -0.5, hi = 1, sum = 0, points = 0;
      for (const c of cycles) {
        const t = c.valves[valve];
        for (let i = 0; i < t.measured_mm.length; i++) {
          for (const v of [t.desired_mm[i], t.measured_mm[i]]) if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
          if (t.measured_mm[i] !== null) { sum += t.measured_mm[i]; points += 1; }
        }
      }
      hi = Math.ceil(hi * 1.08);
      lo = Math.floor(lo * 2) / 2;
      const x = (cycle, deg) => left + (right - left) * (((cycle - c0) * 720 + deg) / span);
      const y = (mm) => bottom - (bottom - top) * (mm - lo) / (hi - lo);
      const stepMm = hi - lo > 12 ? 2 : 1;
      for (let mm = Math.ceil(lo / stepMm) * stepMm; mm <= hi; mm += stepMm) {
        g.strokeStyle = mm === 0 ? "#c2c8cf" : "#eef0f3";
        g.beginPath(); g.moveTo(left, y(mm)); g.lineTo(right, y(mm)); g.stroke();
        label(g, String(mm), left - 4, y(mm) + 4, "right");
      }
      for (const c of cycles) {
        const x0 = x(c.cycle, 0);
        g.strokeStyle = "#9aa3ad";
        g.beginPath(); g.moveTo(x0, top - 12); g.lineTo(x0, bottom + strip + 2); g.stroke();
        label(g, `cycle ${c.cycle}`, x0 + 3, top - 3);
        for (const deg of [180, 360, 540]) label(g, String(deg), x(c.cycle, deg), h - 4, "center");
        const t = c.valves[valve];
        for (let i = 0; i < t.mode.length; i++) { // control mode along the trace
          const xa = x(c.cycle, c.crank_deg[i]);
          const xb = i + 1 < t.mode.length ? x(c.cycle, c.crank_deg[i + 1]) : x(c.cycle, 720);
          g.fillStyle = MODE_COLORS[t.mode[i]] || "#000";
          g.fillRect(xa, bottom + 2, Math.max(0.5, xb - xa), strip);
        }
        for (const [name, style, dash] of [["desired_mm", "#1d232b", [5, 3]], ["measured_mm", color, []]]) {
          g.strokeStyle = style;
          g.setLineDash(dash);
          g.lineWidth = name === "measured_mm" ? 1.6 : 1.2;
          g.beginPath();
          let pen = false;
          t[name].forEach((v, i) => {
            if (v === null || c.crank_deg[i] === null) { pen = false; return; }
            if (pen) g.lineTo(x(c.cycle, c.crank_deg[i]), y(v)); else g.moveTo(x(c.cycle, c.crank_deg[i]), y(v));
            pen = true;
          });
          g.stroke();
        }
        g.setLineDash([]);
        g.lineWidth = 1;
      }
      canvas.dataset.cycles = `${c0}-${cN}`;
      canvas.dataset.points = String(points);
      canvas.dataset.measuredSum = sum.toFixed(4);
    }
    const last = cycles[cycles.length - 1];
    $("trace-drawn").textContent = `cycles ${c0}-${cN} drawn: every ${last.stride === 1 ? "" : ordinal(last.stride) + " "}tick of ${last.ticks} a cycle, `
      + `at ${new Date().toLocaleTimeString()}`;
    $("trace-drawn").dataset.cycles = `${c0}-${cN}`;
    drawTraceReadout();
  }

  function drawTraceReadout() {
    const cycles = view.traces;
    const modes = view.rig ? view.rig.modes || {} : {};
    fill($("trace-readout").tBodies[0], VALVES.map((v) => {
      if (!cycles.length) return [v, modes[v] || "-", "-", "-", "-"];
      const t = cycles[cycles.length - 1].valves[v];
      const peak = (a) => Math.max(...a.filter((x) => x !== null));
      let err = 0;
      for (const c of cycles) {
        const tc = c.valves[v];
        tc.measured_mm.forEach((m, i) => {
          if (m !== null && tc.desired_mm[i] !== null) err = Math.max(err, Math.abs(m - tc.desired_mm[i]));
        });
      }
      return [v, modes[v] || "-", fmt(peak(t.desired_mm), 3), fmt(peak(t.measured_mm), 3), fmt(err, 3)];
    }));
  }

  // ------------------------------------------------------------------------------------ controls
  function wireControls() {
    const token = $("token");
    token.value = sessionStorage.getItem(TOKEN_KEY) || "";
    token.addEventListener("input", () => {
      if (token.value.trim()) sessionStorage.setItem(TOKEN_KEY, token.value.trim());
      else sessionStorage.removeItem(TOKEN_KEY);
    });
    $("token-forget").addEventListener("click", () => {
      token.value = "";
      sessionStorage.removeItem(TOKEN_KEY);
    });
    $("token-form").addEventListener("submit", (event) => event.preventDefault());

    $("preset").addEventListener("change", () => { $("preset").dataset.chosen = "yes"; });
    $("preset-form").addEventListener("submit", (event) => {
      event.preventDefault();
      const preset = $("preset").value;
      write("strategy", "PUT", "strategy", { preset },
            (d) => `${d.strategy.name || preset} from cycle ${d.cycle}`);
    });

    const kind = $("transient-kind");
    const showKind = () => {
      const mode = kind.value === "mode";
      $("transient-value-field").hidden = mode;
      $("transient-preset-field").hidden = !mode;
      $("transient-unit").textContent = kind.value === "lift" ? "mm" : "deg";
    };
    kind.addEventListener("change", showKind);
    showKind();
    $("transient-form").addEventListener("submit", (event) => {
      event.preventDefault();
      const body = { kind: kind.value, ramp_cycles: numberOrUndefined($("transient-ramp").value) ?? 0 };
      const valves = [...document.querySelectorAll("#transient-form input[name=valve]:checked")].map((c) => c.value);
      if (kind.value !== "mode" || valves.length) body.valves = valves;
      if (kind.value === "mode") body.preset = $("transient-preset").value;
      else body.value = numberOrUndefined($("transient-value").value);
      const at = numberOrUndefined($("transient-at").value);
      if (at !== undefined) body.at_cycle = at;
      write("transient", "POST", "transients", body,
            (d) => `#${d.id} ${d.kind} on ${d.valves.join(", ")} at cycle ${d.cycles.join(", ")}`);
    });

    $("recording-form").addEventListener("submit", (event) => {
      event.preventDefault();
      const on = $("recording-start").value;
      const body = { start: { on }, post_s: numberOrUndefined($("recording-post").value) ?? 1 };
      const pre = numberOrUndefined($("recording-pre").value);
      if (pre !== undefined && (on !== "now" || pre !== 0)) body.pre_s = pre;
      write("recording", "POST", "recordings", body, (d) => `#${d.id} armed, waiting for ${d.spec.start.on}`)
        .then(refreshRecordings);
    });

    $("speed-form").addEventListener("submit", (event) => {
      event.preventDefault();
      let body;
      if (event.submitter && event.submitter.value === "breakpoints") {
        const points = parseBreakpoints($("speed-breakpoints").value);
        if (!points) {
          report(false, "speed schedule: write cycle:rpm pairs, for example 100:1000, 140:2000", [], 0);
          return;
        }
        body = { breakpoints: points };
      } else {
        body = { rpm: numberOrUndefined($("speed-rpm").value) };
      }
      write("engine speed", "PUT", "emulator/speed", body, (d) => `schedule ${formatSchedule(d.speed)}`);
    });
  }

  // ------------------------------------------------------------------------------------ start
  function start() {
    wireControls();
    fill($("trace-readout").tBodies[0], VALVES.map((v) => [v, "-", "-", "-", "-"]));
    const retryPresets = () => loadPresets().catch(() => setTimeout(retryPresets, 2000));
    retryPresets();
    every(1000, refreshRig);
    every(() => (view.emulator ? 2000 : 10000), refreshEmulator); // a real rig has no emulator to ask
    every(2000, refreshTransients);
    every(1000, refreshRecordings);
    // at once, then between announced cycles too: the first read makes the API listen and waits for the
    // first whole cycle; until one is drawn, ask again every 250 ms (an empty answer is a few bytes)
    every(() => (view.traces.length ? 1000 : 250), fetchTraces);
    loadHistory().then(openStream);
    window.addEventListener("resize", () => {
      drawHistory();
      if (view.traces.length) drawTraces();
    });
  }

  start();
})();
