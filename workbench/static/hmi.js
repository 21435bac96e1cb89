// DAMMRL patient indicator: renders the session state pushed by workbench.hmi.HmiServer over
// Server-Sent Events (/events). No libraries, no network resources besides this server.
//
// Liveness: the server sends an event at least every heartbeat_s (0.25 s). When none arrived for
// stale_after_s (1 s) the page shows "Connection lost" (body[data-stale="true"]); when the link is
// still silent after 3 * stale_after_s it drops the EventSource and opens a new one, so a half-open
// connection (Wi-Fi gone, socket never closed) recovers as well as a refused one.
"use strict";

(function () {
  const LABELS = {
    "-2": "Press heel hard", "-1": "Press heel", "0": "Rest", "1": "Press toes", "2": "Press toes hard",
  };
  const STATUS_TEXT = {
    running: "Running", paused: "Paused", protective_stop: "Protective stop", finished: "Finished",
  };
  const NOT_RUNNING_LABEL = {
    paused: "Paused \u2014 relax", protective_stop: "Stopped \u2014 relax your foot",
    finished: "Well done \u2014 session finished",
  };
  const PIVOT = [140, 120];
  const SVG_NS = "http://www.w3.org/2000/svg";

  let cfg = { heartbeat_s: 0.25, stale_after_s: 1.0, angle_range_deg: [-30, 40] };
  let source = null;
  let openedAt = 0;         // performance.now() when the current EventSource was created
  let lastEventAt = 0;      // ... when the last event of any kind arrived
  let stateAge = null;      // server-side age [s] of the latest state, as of lastEventAt
  let state = null;         // latest state
  let reconnectTimer = null;

  const $ = (id) => document.getElementById(id);
  const body = document.body;

  function now() { return performance.now(); }

  function connect() {
    if (reconnectTimer !== null) { clearTimeout(reconnectTimer); reconnectTimer = null; }
    if (source !== null) source.close();
    source = new EventSource("/events");
    openedAt = now();
    source.addEventListener("hello", (e) => {
      cfg = JSON.parse(e.data);
      body.dataset.connections = String(Number(body.dataset.connections || 0) + 1);
      buildScale();
      heard(null);
    });
    source.addEventListener("state", (e) => {
      const s = JSON.parse(e.data);
      heard(s.age_s);
      render(s);
    });
    source.addEventListener("heartbeat", (e) => { heard(JSON.parse(e.data).state_age_s); });
    source.onerror = () => {
      // The browser retries by itself (retry: 500 ms) unless it gave up (CLOSED); then we do.
      // Staleness is left to the watchdog, so a reconnect faster than stale_after_s is invisible.
      if (source.readyState === EventSource.CLOSED && reconnectTimer === null) {
        reconnectTimer = setTimeout(connect, 500);
      }
    };
  }

  function heard(ageS) {
    lastEventAt = now();
    if (ageS !== null && ageS !== undefined) stateAge = ageS;
  }

  function watchdog() {
    const t = now();
    const silentS = (t - lastEventAt) / 1000;
    if (lastEventAt === 0 || silentS > cfg.stale_after_s) {
      setStale(lastEventAt === 0 ? "Connecting\u2026" : "Connection lost \u2014 reconnecting\u2026");
      if ((t - openedAt) / 1000 > 3 * cfg.stale_after_s && silentS > 3 * cfg.stale_after_s) connect();
      return;
    }
    // Connected, but the runtime stopped publishing while the session is running.
    const ageS = stateAge === null ? 0 : stateAge + silentS;
    if (state !== null && state.status === "running" && ageS > 2 * cfg.stale_after_s) {
      setStale("No data from the robot");
    } else {
      setLive();
    }
  }

  function setStale(text) {
    const banner = $("stale-banner");
    if (banner.textContent !== text) banner.textContent = text;
    body.dataset.stale = "true";
  }

  function setLive() { body.dataset.stale = "false"; }

  function digitText(v) { return v < 0 ? "\u2212" + String(-v) : String(v); }

  function fmtAngle(x) { return (x < 0 ? "\u2212" : "") + Math.abs(x).toFixed(1); }

  function fmtTime(t) {
    const s = Math.max(0, Math.floor(t));
    return Math.floor(s / 60) + ":" + String(s % 60).padStart(2, "0");
  }

  function clampAngle(a) {
    const [lo, hi] = cfg.angle_range_deg;
    return Math.min(hi, Math.max(lo, a));
  }

  function render(s) {
    state = s;
    const v = String(s.indicator);
    body.dataset.indicator = v;
    body.dataset.status = s.status;
    $("indicator-digit").textContent = digitText(s.indicator);
    $("indicator-label").textContent = s.status !== "running" ? NOT_RUNNING_LABEL[s.status]
      : (s.prompt ? s.prompt : LABELS[v]);
    $("status-text").textContent = STATUS_TEXT[s.status] || s.status;
    $("cause").textContent = s.cause ? s.cause : (s.status === "protective_stop" ? "(no cause given)" : "");
    $("session-time").textContent = fmtTime(s.time_s);
    $("target-angle").textContent = fmtAngle(s.target_angle_deg);
    $("actual-angle").textContent = fmtAngle(s.actual_angle_deg);
    // Positive angle = plantarflexion (toes down) = clockwise in SVG coordinates (toes to the right).
    $("target-pedal").setAttribute("transform", `rotate(${clampAngle(s.target_angle_deg)} ${PIVOT[0]} ${PIVOT[1]})`);
    $("actual-pedal").setAttribute("transform", `rotate(${clampAngle(s.actual_angle_deg)} ${PIVOT[0]} ${PIVOT[1]})`);
  }

  function svg(tag, attrs, text) {
    const el = document.createElementNS(SVG_NS, tag);
    for (const [k, val] of Object.entries(attrs)) el.setAttribute(k, val);
    if (text !== undefined) el.textContent = text;
    return el;
  }

  function buildScale() {
    const g = $("gauge-scale");
    while (g.firstChild) g.removeChild(g.firstChild);
    const [lo, hi] = cfg.angle_range_deg;
    const R = 142;
    const point = (deg, r) => {
      const a = (deg * Math.PI) / 180;
      return [PIVOT[0] + r * Math.cos(a), PIVOT[1] + r * Math.sin(a)];
    };
    const [x0, y0] = point(lo, R);
    const [x1, y1] = point(hi, R);
    g.appendChild(svg("path", { d: `M${x0} ${y0} A${R} ${R} 0 0 1 ${x1} ${y1}`, class: "tick", fill: "none" }));
    for (let d = Math.ceil(lo / 5) * 5; d <= hi; d += 5) {
      const major = d % 10 === 0;
      const [ax, ay] = point(d, R - (major ? 12 : 7));
      const [bx, by] = point(d, R);
      g.appendChild(svg("line", { x1: ax, y1: ay, x2: bx, y2: by, class: major ? "tick major" : "tick" }));
      if (major) {
        const [lx, ly] = point(d, R + 14);
        g.appendChild(svg("text", { x: lx, y: ly, class: "tick-label" }, d < 0 ? "\u2212" + -d : String(d)));
      }
    }
    const [ux, uy] = point(lo, R + 14);
    const [dx, dy] = point(hi, R + 14);
    g.appendChild(svg("text", { x: ux - 20, y: Math.max(12, uy - 22), class: "scale-note" }, "toes up"));
    g.appendChild(svg("text", { x: dx - 30, y: Math.min(234, dy + 22), class: "scale-note" }, "toes down"));
  }

  buildScale();
  setStale("Connecting\u2026");
  connect();
  setInterval(watchdog, 100);
})();
