// persense operator's console: plain SVG, no library, nothing loaded from elsewhere.
// Map frame: x east, y north, metres; drawn with SVG y = -north. Heading from north,
// clockwise (degrees), which is SVG's rotate() with north up.
"use strict";

(() => {
  const NS = "http://www.w3.org/2000/svg";
  const $ = (id) => document.getElementById(id);
  const svg = $("map");
  const world = $("world");
  const L = (name) => $("l-" + name);
  const UAV_COLOURS = ["#ffd166", "#4fb3ff", "#c792ea", "#7fdbca", "#f78c6c", "#addb67"];

  // What the page knows; exposed as window.persense for the operator's devtools and tests.
  const P = {
    map: null, state: null, plan: null, trails: {}, visibility: [], detections: [],
    trailS: 60, historyS: 300, frames: 0, plans: 0, connected: false, live: true,
    timeline: null, commands: [], horizonStep: 1, view: null,
  };
  window.persense = P;

  // -- the token: from the URL's fragment (never sent to a server), else asked for -------
  let token = null;
  const fromHash = new URLSearchParams(location.hash.slice(1)).get("token");
  if (fromHash) {
    token = fromHash;
    sessionStorage.setItem("persense.token", token);
    history.replaceState(null, "", location.pathname);  // out of the address bar
  } else {
    token = sessionStorage.getItem("persense.token");
  }

  const el = (tag, attrs, parent) => {
    const e = document.createElementNS(NS, tag);
    for (const k in attrs) e.setAttribute(k, attrs[k]);
    if (parent) parent.appendChild(e);
    return e;
  };
  const fmt = (v, d = 1) => (v === null || v === undefined || !isFinite(v)) ? "–" : Number(v).toFixed(d);
  const pts = (list) => list.map((p) => p[0] + "," + (-p[1])).join(" ");

  // -- view: pan and zoom over the viewBox ---------------------------------------------
  function setView(v) {
    P.view = v;
    svg.setAttribute("viewBox", `${v.x} ${v.y} ${v.w} ${v.h}`);
    drawScaled();
  }
  // The map and, once known, every UAV and the track (UAVs often circle outside the city).
  function fitView() {
    let [x0, y0, x1, y1] = P.map.bounds;
    const st = P.state;
    const more = st ? [...st.uavs, st.track].filter((p) => p && p.x !== null) : [];
    for (const p of more) {
      x0 = Math.min(x0, p.x); y0 = Math.min(y0, p.y); x1 = Math.max(x1, p.x); y1 = Math.max(y1, p.y);
    }
    const r = svg.getBoundingClientRect();
    const pad = 0.08 * Math.max(x1 - x0, y1 - y0) + 150;  // room for the loiter circles
    let w = x1 - x0 + 2 * pad, h = y1 - y0 + 2 * pad;
    const aspect = r.width / Math.max(r.height, 1);
    if (w / h < aspect) w = h * aspect; else h = w / aspect;
    setView({ x: (x0 + x1) / 2 - w / 2, y: -(y0 + y1) / 2 - h / 2, w, h });
  }
  // Metres per screen pixel (markers keep their size on screen).
  const mpp = () => P.view ? P.view.w / Math.max(svg.getBoundingClientRect().width, 1) : 1;
  function toMap(clientX, clientY) {
    const r = svg.getBoundingClientRect();
    const s = mpp();
    return [P.view.x + (clientX - r.left) * s, -(P.view.y + (clientY - r.top) * s)];
  }
  function toClient(x, y) {
    const r = svg.getBoundingClientRect();
    const s = mpp();
    return [r.left + (x - P.view.x) / s, r.top + (-y - P.view.y) / s];
  }
  P.toClient = toClient;
  P.toMap = toMap;

  let drag = null;
  svg.addEventListener("pointerdown", (ev) => {
    drag = { x: ev.clientX, y: ev.clientY, v: { ...P.view }, moved: false };
    svg.setPointerCapture(ev.pointerId);
  });
  svg.addEventListener("pointermove", (ev) => {
    if (P.view) {
      const [x, y] = toMap(ev.clientX, ev.clientY);
      $("cursor").textContent = `x ${x.toFixed(0)} m  y ${y.toFixed(0)} m`;
    }
    if (!drag) return;
    const dx = ev.clientX - drag.x, dy = ev.clientY - drag.y;
    if (Math.abs(dx) + Math.abs(dy) > 4) drag.moved = true;
    if (!drag.moved) return;
    svg.classList.add("dragging");
    const s = drag.v.w / svg.getBoundingClientRect().width;
    setView({ ...drag.v, x: drag.v.x - dx * s, y: drag.v.y - dy * s });
  });
  svg.addEventListener("pointerup", (ev) => {
    const click = drag && !drag.moved;
    drag = null;
    svg.classList.remove("dragging");
    if (click && cueArmed) cueAt(...toMap(ev.clientX, ev.clientY));
  });
  svg.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    const k = Math.exp(ev.deltaY * 0.0015);
    const [mx, my] = toMap(ev.clientX, ev.clientY);
    const v = P.view;
    const sx = mx - v.x, sy = -my - v.y;
    setView({ x: mx - sx * k, y: -my - sy * k, w: v.w * k, h: v.h * k });
  }, { passive: false });
  svg.addEventListener("dblclick", () => P.map && fitView());
  window.addEventListener("resize", () => P.map && fitView());

  // -- the city ---------------------------------------------------------------------------
  function heightColour(h, hmax) {
    const t = Math.max(0, Math.min(1, h / Math.max(hmax, 1)));
    // Dark slate (low) through steel blue to pale blue-grey (tall).
    const a = [52, 66, 84], b = [64, 104, 156], c = [178, 196, 222];
    const mix = (p, q, u) => p.map((v, i) => Math.round(v + (q[i] - v) * u));
    const rgb = t < 0.6 ? mix(a, b, t / 0.6) : mix(b, c, (t - 0.6) / 0.4);
    return `rgb(${rgb.join(",")})`;
  }
  function drawMap() {
    const m = P.map;
    // The credit the map's data asks for wherever it is shown (an OpenStreetMap import's).
    $("attribution").textContent = m.attribution || "";
    $("attribution").hidden = !m.attribution;
    const hmax = m.max_height || 1;
    for (const b of m.buildings) {
      el("polygon", { points: pts(b.footprint), fill: heightColour(b.height, hmax),
        stroke: "#0b1015", "stroke-width": 0.6, "data-height": b.height }, L("buildings"));
    }
    for (const r of m.roads) {
      el("polyline", { points: pts(r.points), fill: "none", stroke: "#2e3a48",
        "stroke-width": r.width, "stroke-linecap": "round", "stroke-linejoin": "round",
        "data-oneway": r.oneway ? 1 : 0 }, L("roads"));
    }
    drawArrows();
    const stops = [0, 0.25, 0.5, 0.75, 1].map((t) => heightColour(t * hmax, hmax));
    $("legend-bar").style.background = `linear-gradient(90deg, ${stops.join(",")})`;
    $("legend-max").textContent = `${fmt(hmax, 0)} m`;
  }
  // One-way arrows every ~120 m along each one-way road, in its driving direction.
  function drawArrows() {
    const g = L("oneway");
    g.replaceChildren();
    for (const r of P.map.roads) {
      if (!r.oneway) continue;
      const p = r.points;
      let total = 0;
      const seg = [];
      for (let i = 1; i < p.length; i++) {
        const l = Math.hypot(p[i][0] - p[i - 1][0], p[i][1] - p[i - 1][1]);
        seg.push(l); total += l;
      }
      const n = Math.max(1, Math.round(total / 120));
      for (let k = 0; k < n; k++) {
        let s = (k + 0.5) * total / n, i = 0;
        while (i < seg.length - 1 && s > seg[i]) { s -= seg[i]; i++; }
        const u = seg[i] > 0 ? s / seg[i] : 0;
        const x = p[i][0] + (p[i + 1][0] - p[i][0]) * u;
        const y = p[i][1] + (p[i + 1][1] - p[i][1]) * u;
        const hdg = Math.atan2(p[i + 1][0] - p[i][0], p[i + 1][1] - p[i][1]) * 180 / Math.PI;
        const a = Math.min(r.width * 0.45, 6);
        el("path", { d: `M ${-a} ${a} L 0 ${-a} L ${a} ${a}`, fill: "none",
          stroke: "#8fa3b8", "stroke-width": Math.max(a * 0.35, 0.8),
          transform: `translate(${x} ${-y}) rotate(${hdg})`, class: "oneway" }, g);
      }
    }
  }

  // -- dynamic layers ---------------------------------------------------------------------
  const colourOf = (sysid) => UAV_COLOURS[(sysid - 1) % UAV_COLOURS.length];

  // Markers and trails are kept and moved (not rebuilt) at every frame: the page stays light
  // on the machine that also runs the daemon.
  const marks = {};
  function drawUavs() {
    const st = P.state;
    if (!st) return;
    const g = L("uavs");
    const s = mpp();
    const present = new Set();
    for (const u of st.uavs) {
      if (u.x === null || u.y === null) continue;
      present.add(String(u.sysid));
      let m = marks[u.sysid];
      if (!m) {
        const c = colourOf(u.sysid);
        const body = el("g", { class: "uav", "data-sysid": u.sysid }, g);
        const shape = el("path", { d: "M 0 -11 L 8 9 L 0 4 L -8 9 Z", stroke: "#0b1015",
          "stroke-width": 1.5 }, body);
        const label = el("text", { fill: c, "font-weight": 600 }, g);
        m = marks[u.sysid] = { body, shape, label, colour: c };
      }
      m.body.setAttribute("transform",
        `translate(${u.x} ${-u.y}) rotate(${u.heading_deg || 0}) scale(${s})`);
      m.body.dataset.x = u.x; m.body.dataset.y = u.y;
      m.shape.setAttribute("fill", u.live ? m.colour : "#59626d");
      m.label.setAttribute("x", u.x + 12 * s); m.label.setAttribute("y", -u.y - 10 * s);
      m.label.setAttribute("font-size", 12 * s);
      const text = `${u.sysid} ${u.mode_name || ""}`;
      if (m.label.textContent !== text) m.label.textContent = text;
    }
    for (const k in marks) {
      if (!present.has(k)) { marks[k].body.remove(); marks[k].label.remove(); delete marks[k]; }
    }
  }
  const trailLines = {};
  function drawTrails() {
    const g = L("trails");
    for (const sysid in P.trails) {
      const tr = P.trails[sysid];
      let line = trailLines[sysid];
      if (!line) {
        line = trailLines[sysid] = el("polyline", { fill: "none", stroke: colourOf(+sysid),
          "stroke-opacity": 0.55, "stroke-width": 1.6, "vector-effect": "non-scaling-stroke",
          class: "trail", "data-sysid": sysid }, g);
      }
      line.setAttribute("points", tr.map((p) => p[1] + "," + (-p[2])).join(" "));
    }
  }
  function drawPlan() {
    const plan = P.plan;
    const gp = L("paths"), gh = L("heat"), gd = L("detections"), ge = L("estimate");
    gp.replaceChildren(); ge.replaceChildren(); gd.replaceChildren();
    if (plan) {
      for (const sysid in plan.paths) {
        el("polyline", { points: pts(plan.paths[sysid]), fill: "none", stroke: colourOf(+sysid),
          "stroke-width": 2, "stroke-dasharray": "6 4", "vector-effect": "non-scaling-stroke",
          class: "path", "data-sysid": sysid }, gp);
      }
      const e = plan.estimate;
      if (e && e.x !== null) {
        let rx = e.sigma || 1, ry = e.sigma || 1, ang = 0;
        if (e.cov) {
          // 95 % ellipse of the 2x2 covariance [sxx, sxy, syy]: chi-square(2) 5.991.
          const [a, b, c] = e.cov;
          const mid = (a + c) / 2, d = Math.sqrt(((a - c) / 2) ** 2 + b * b);
          const k = Math.sqrt(5.991);
          rx = k * Math.sqrt(Math.max(mid + d, 0)); ry = k * Math.sqrt(Math.max(mid - d, 0));
          ang = 0.5 * Math.atan2(2 * b, a - c) * 180 / Math.PI;
        }
        el("ellipse", { cx: 0, cy: 0, rx: Math.max(rx, 0.5), ry: Math.max(ry, 0.5),
          transform: `translate(${e.x} ${-e.y}) rotate(${-ang})`, fill: "rgba(255,122,182,0.12)",
          stroke: "#ff7ab6", "stroke-width": 1.5, "vector-effect": "non-scaling-stroke",
          id: "estimate", "data-x": e.x, "data-y": e.y }, ge);
        const s = mpp();
        el("circle", { cx: e.x, cy: -e.y, r: 3.5 * s, fill: "#ff7ab6" }, ge);
        // A ring of fixed size on screen: the estimate stays visible at any zoom.
        el("circle", { cx: e.x, cy: -e.y, r: 9 * s, fill: "none", stroke: "#ffffff",
          "stroke-width": 1.5, "stroke-opacity": 0.8, "vector-effect": "non-scaling-stroke" }, ge);
        if (e.vx !== null && (e.vx || e.vy)) {
          el("line", { x1: e.x, y1: -e.y, x2: e.x + e.vx * 5, y2: -(e.y + e.vy * 5),
            stroke: "#ff7ab6", "stroke-width": 1.5, "vector-effect": "non-scaling-stroke" }, ge);
        }
      }
    }
    const s = mpp();
    for (const d of P.detections) {
      el("circle", { cx: d.x, cy: -d.y, r: 2.5 * s, class: "detection",
        fill: d.accepted ? "#ff7ab6" : "none", stroke: "#ff7ab6",
        "stroke-width": 1, "vector-effect": "non-scaling-stroke" }, gd);
    }
    drawHeat(gh);
  }
  function drawHeat(g) {
    g.replaceChildren();
    const pred = P.plan && P.plan.prediction;
    const slider = $("horizon-step");
    if (!pred || !pred.steps.length) { $("horizon-label").textContent = "–"; return; }
    slider.max = pred.steps.length;
    const m = Math.min(P.horizonStep, pred.steps.length);
    slider.value = m;
    $("horizon-label").textContent = `m = ${m} of ${pred.steps.length}, t + ${fmt(m * pred.dt, 0)} s`;
    const cells = pred.steps[m - 1];
    const pmax = cells.reduce((a, c) => Math.max(a, c[2]), 1e-9);
    const h = pred.cell_size / 2;
    for (const [x, y, p] of cells) {
      const u = p / pmax;
      el("rect", { x: x - h, y: -y - h, width: 2 * h, height: 2 * h, class: "heat",
        fill: u > 0.66 ? "#ffd000" : u > 0.33 ? "#ff6a00" : "#d0203a",
        "fill-opacity": (0.25 + 0.6 * u).toFixed(2), "data-p": p }, g);
    }
  }
  function drawScaled() { drawUavs(); drawPlan(); }

  // -- panels ----------------------------------------------------------------------------
  function modeClass(name) {
    if (!name) return "";
    return /GUIDED|OFFBOARD/.test(name) ? "mode-guided" : /LOITER|HOLD/.test(name) ? "mode-loiter" : "";
  }
  const rows = {};
  // The daemon's record of the newest operator commands (status last_commands), whoever sent
  // them: this page, persense cmd, another console, a script over MQTT.
  let lastCommandsKey = "";
  function drawLastCommands(list) {
    const key = JSON.stringify(list);
    if (key === lastCommandsKey) return;
    lastCommandsKey = key;
    const ol = $("log-all");
    ol.replaceChildren();
    for (const c of [...list].reverse()) {
      const li = document.createElement("li");
      const when = document.createElement("span"); when.className = "when";
      when.textContent = c.t === null || c.t === undefined ? "–" : `${fmt(c.t, 1)} s`;
      const what = document.createElement("span"); what.className = "what";
      what.textContent = (c.cmd || "?") + (c.id ? ` (${c.id})` : "");
      const res = document.createElement("span"); res.className = "res " + (c.ok ? "ok" : "bad");
      res.textContent = c.ok ? "ok" : (c.reason || "refused");
      li.append(when, what, res);
      ol.append(li);
    }
  }

  function drawPanels() {
    const st = P.state;
    if (!st) return;
    drawLastCommands(st.last_commands || []);
    $("clock").textContent = st.vehicles_t === null ? "–" : `${fmt(st.vehicles_t, 1)} s`;
    const gd = $("guidance");
    gd.textContent = st.paused ? "PAUSED" : "guiding";
    gd.className = "badge " + (st.paused ? "warn" : "ok");
    if (document.activeElement !== $("level")) $("level").value = st.level;
    if (document.activeElement !== $("planner")) $("planner").value = st.planner;
    // Rows are kept per vehicle and their cells updated: a button under the pointer is never
    // replaced between the press and the release.
    const tb = $("uavs").tBodies[0];
    const seen = new Set();
    for (const u of st.uavs) {
      seen.add(String(u.sysid));
      let row = rows[u.sysid];
      if (!row) {
        const tr = document.createElement("tr");
        tr.dataset.sysid = u.sysid;
        const cells = [0, 1, 2, 3, 4, 5].map(() => tr.appendChild(document.createElement("td")));
        cells[0].textContent = String(u.sysid);
        cells[0].style.color = colourOf(u.sysid);
        const mode = document.createElement("span");
        const held = document.createElement("span");
        held.className = "badge warn";
        cells[1].append(mode, " ", held);
        const link = document.createElement("span");
        cells[2].appendChild(link);
        const btn = document.createElement("button");
        btn.className = "small";
        btn.addEventListener("click", () => send({ cmd: btn.dataset.action, vehicle: u.sysid }));
        cells[5].appendChild(btn);
        tb.appendChild(tr);
        row = rows[u.sysid] = { tr, cells, mode, held, link, btn };
      }
      const link = !u.live ? ["lost", "bad"] : u.uplink !== "ok" ? ["refused", "bad"]
        : u.dropped ? [u.dropped, "warn"] : ["ok", "ok"];
      row.mode.textContent = u.mode_name || "–";
      row.cells[1].className = modeClass(u.mode_name);
      row.cells[1].dataset.mode = u.mode_name || "";
      row.held.textContent = u.held || "";
      row.held.hidden = !u.held;
      row.link.className = "badge " + link[1];
      row.link.textContent = link[0];
      row.cells[3].textContent = fmt(u.z, 0);
      row.cells[4].textContent = fmt(u.heading_deg, 0) + "°";
      // Held by the operator or taken by a pilot: the operator's resume hands it back.
      // While every vehicle is paused only "Resume all" ends the pause.
      const held = u.held === "operator" || u.held === "pilot";
      row.btn.textContent = held ? "Resume" : "Pause";
      row.btn.dataset.action = held ? "resume" : "pause";
      row.btn.disabled = !!st.paused;
      row.btn.title = st.paused ? "every vehicle is paused: Resume all ends the pause" : "";
    }
    for (const k in rows) if (!seen.has(k)) { rows[k].tr.remove(); delete rows[k]; }
    const t = st.track;
    $("t-pos").textContent = t ? `${fmt(t.x, 0)}, ${fmt(t.y, 0)} m` : "no track";
    $("t-sigma").textContent = t ? `${fmt(t.sigma, 1)} m` : "–";
    $("t-lost").textContent = t ? (t.lost_for > 0 ? `${fmt(t.lost_for, 1)} s ago` : "in sight") : "–";
    $("t-dets").textContent = `${P.detections.length} in the last 20 s`;
    $("v-pred").textContent = st.predicted_visibility === null ? "–" : `${fmt(100 * st.predicted_visibility, 0)} %`;
    $("v-meas").textContent = st.measured_visibility === null ? "–"
      : `${fmt(100 * st.measured_visibility, 0)} % of ${P.visibility.length} steps`;
    drawCounters(st);
  }
  const COUNTERS = [
    ["steps", "steps"], ["steps_short", "short steps"], ["detections_accepted", "detections"],
    ["track_resets", "track resets"], ["commands_ok", "commands ok"],
    ["commands_failed", "commands failed"], ["operator_commands", "operator cmds"],
    ["vehicles_lost", "vehicles lost"], ["packets_received", "packets in"],
    ["packets_rejected", "packets refused"], ["plan_errors", "plan errors"],
    ["tlog_records_dropped", "tlog dropped"],
  ];
  function drawCounters(st) {
    const dl = $("counters");
    dl.replaceChildren();
    const add = (k, v) => {
      const dt = document.createElement("dt"); dt.textContent = k;
      const dd = document.createElement("dd"); dd.textContent = v;
      dl.append(dt, dd);
    };
    const c = st.counters || {};
    for (const [key, label] of COUNTERS) if (key in c) add(label, c[key]);
    const lat = st.latency_ms || {};
    add("latency med", lat.median === null || lat.median === undefined ? "–" : `${fmt(lat.median, 1)} ms`);
    add("latency p99", lat.p99 === null || lat.p99 === undefined ? "–" : `${fmt(lat.p99, 1)} ms`);
    const con = P.console || {};
    add("page frames", P.frames);
    add("frames dropped", con.frames_dropped ?? 0);
    const rejected = Object.values(con.rejected || {}).reduce((a, b) => a + b, 0);
    add("requests refused", rejected);
  }
  function drawVisPlot() {
    const g = $("visplot");
    g.replaceChildren();
    const W = 340, H = 90;
    const now = P.state && P.state.vehicles_t !== null ? P.state.vehicles_t
      : (P.visibility.length ? P.visibility[P.visibility.length - 1][0] : 0);
    const t0 = now - P.historyS;
    const X = (t) => (t - t0) / P.historyS * W;
    for (let f = 0.25; f < 1; f += 0.25) {
      el("line", { x1: 0, x2: W, y1: H - f * (H - 4), y2: H - f * (H - 4), stroke: "#1f2a36" }, g);
    }
    const dt = P.plan && P.plan.prediction ? P.plan.prediction.dt : 1;
    const bw = Math.max(dt / P.historyS * W, 1);
    let line = "";
    for (const [t, seen, pv] of P.visibility) {
      if (t < t0) continue;
      el("rect", { x: X(t) - bw, y: seen ? H - 12 : H - 5, width: bw, height: seen ? 12 : 5,
        fill: seen ? "#3ecf8e" : "#5a1f2c", class: seen ? "seen" : "unseen" }, g);
      if (pv !== null) line += `${X(t).toFixed(1)},${(H - pv * (H - 4)).toFixed(1)} `;
    }
    if (line) el("polyline", { points: line, fill: "none", stroke: "#4fb3ff", "stroke-width": 1.5 }, g);
    $("v-span").textContent = `last ${Math.round(P.historyS / 60)} min`;
  }

  // -- commands ----------------------------------------------------------------------------
  function logCommand(payload) {
    const li = document.createElement("li");
    const when = document.createElement("span"); when.className = "when";
    when.textContent = new Date().toLocaleTimeString();
    const what = document.createElement("span"); what.className = "what";
    what.textContent = JSON.stringify(payload);
    const res = document.createElement("span"); res.className = "res wait"; res.textContent = "…";
    li.append(when, what, res);
    $("log").prepend(li);
    const entry = { payload, result: null, ok: null };
    P.commands.push(entry);
    return (ok, text) => {
      res.className = "res " + (ok ? "ok" : "bad");
      res.textContent = text;
      entry.ok = ok; entry.result = text;
    };
  }
  async function send(payload) {
    const done = logCommand(payload);
    try {
      const r = await fetch("/api/command", {
        method: "POST", body: JSON.stringify(payload),
        headers: { "Authorization": "Bearer " + token, "Content-Type": "application/json" },
      });
      const body = await r.json().catch(() => ({}));
      if (r.ok && body.ok) done(true, "ok");
      else done(false, `${r.status}: ${body.error || r.statusText}`);
      if (r.status === 401) askToken();
    } catch (err) {
      done(false, `no answer: ${err}`);
    }
  }
  P.send = send;
  $("pause-all").addEventListener("click", () => send({ cmd: "pause" }));
  $("resume-all").addEventListener("click", () => send({ cmd: "resume" }));
  $("level").addEventListener("change", (ev) => send({ cmd: "level", level: ev.target.value }));
  $("planner").addEventListener("change", (ev) => send({ cmd: "planner", planner: ev.target.value }));
  let cueArmed = false;
  function armCue(on) {
    cueArmed = on;
    $("cue-arm").classList.toggle("armed", on);
    svg.classList.toggle("cueing", on);
    $("cue-hint").hidden = !on;
  }
  $("cue-arm").addEventListener("click", () => armCue(!cueArmed));
  document.addEventListener("keydown", (ev) => { if (ev.key === "Escape") armCue(false); });
  // Map frame (ENU at the map's WGS-84 origin, m) to latitude and longitude, degrees: the
  // inverse of planner.geodesy.GeodeticOrigin.to_enu (ECEF, then Bowring's iteration).
  function enuToGeodetic(o, e, n) {
    const A = 6378137.0, F = 1 / 298.257223563, E2 = F * (2 - F);
    const rad = Math.PI / 180;
    const phi0 = o.lat * rad, lam0 = o.lon * rad;
    const sp = Math.sin(phi0), cp = Math.cos(phi0), sl = Math.sin(lam0), cl = Math.cos(lam0);
    const N0 = A / Math.sqrt(1 - E2 * sp * sp);
    const X = (N0 + o.alt) * cp * cl - sl * e - sp * cl * n;
    const Y = (N0 + o.alt) * cp * sl + cl * e - sp * sl * n;
    const Z = (N0 * (1 - E2) + o.alt) * sp + cp * n;
    const p = Math.hypot(X, Y);
    let phi = Math.atan2(Z, p * (1 - E2));
    for (let i = 0; i < 6; i++) {
      const s = Math.sin(phi), N = A / Math.sqrt(1 - E2 * s * s);
      const h = p / Math.cos(phi) - N;
      phi = Math.atan2(Z, p * (1 - E2 * N / (N + h)));
    }
    return [phi / rad, Math.atan2(Y, X) / rad];
  }
  P.enuToGeodetic = enuToGeodetic;
  function cueAt(x, y) {
    armCue(false);
    const [lat, lon] = enuToGeodetic(P.map.origin, x, y);
    const sigma = Math.max(1, Number($("cue-sigma").value) || 30);
    const g = L("cue");
    g.replaceChildren();
    const s = mpp();
    el("path", { d: `M ${x - 9 * s} ${-y} L ${x + 9 * s} ${-y} M ${x} ${-y - 9 * s} L ${x} ${-y + 9 * s}`,
      stroke: "#4fb3ff", "stroke-width": 2, "vector-effect": "non-scaling-stroke", id: "cue-mark" }, g);
    el("circle", { cx: x, cy: -y, r: sigma, fill: "none", stroke: "#4fb3ff",
      "stroke-dasharray": "4 3", "vector-effect": "non-scaling-stroke" }, g);
    P.lastCue = { x, y, lat, lon, sigma };
    send({ cmd: "cue", lat: +lat.toFixed(8), lon: +lon.toFixed(8), sigma });
  }
  $("horizon-step").addEventListener("input", (ev) => {
    P.horizonStep = +ev.target.value;
    drawHeat(L("heat"));
  });
  $("timeline-t").addEventListener("change", async (ev) => {
    await fetch("/api/seek", { method: "POST", body: JSON.stringify({ t: +ev.target.value }),
      headers: { "Authorization": "Bearer " + token, "Content-Type": "application/json" } });
  });

  // -- the WebSocket -----------------------------------------------------------------------
  function onState(msg) {
    P.state = msg.status;
    if (msg.console) P.console = msg.console;
    P.frames += 1;
    for (const u of P.state.uavs) {
      if (u.t === null || u.x === null) continue;
      const tr = P.trails[u.sysid] || (P.trails[u.sysid] = []);
      if (tr.length && u.t < tr[tr.length - 1][0]) tr.length = 0;
      if (!tr.length || u.t > tr[tr.length - 1][0]) tr.push([u.t, u.x, u.y]);
      while (tr.length && tr[0][0] < u.t - P.trailS) tr.shift();
    }
    if (msg.timeline) showTimeline(msg.timeline);
    if (!renderDue) { renderDue = true; requestAnimationFrame(render); }
  }
  // At most one render per display frame; the tables and the plot four times a second.
  let renderDue = false, panelsAt = 0;
  function render(now) {
    renderDue = false;
    drawUavs(); drawTrails();
    if (now - panelsAt >= 250) {
      panelsAt = now;
      drawPanels();
      if (P.state && P.state.vehicles_t !== null) drawVisPlot();
    }
  }
  function onPlan(msg) {
    P.plan = msg.plan;
    P.plans += 1;
    P.detections = msg.detections || [];
    const known = new Set(P.visibility.map((v) => v[0]));
    for (const v of msg.visibility || []) if (!known.has(v[0])) P.visibility.push(v);
    P.visibility.sort((a, b) => a[0] - b[0]);
    const now = P.visibility.length ? P.visibility[P.visibility.length - 1][0] : 0;
    while (P.visibility.length && P.visibility[0][0] < now - P.historyS) P.visibility.shift();
    drawPlan(); drawVisPlot();
  }
  function showTimeline(tl) {
    P.timeline = tl;
    const box = $("timeline");
    box.hidden = false;
    const s = $("timeline-t");
    s.min = tl.start; s.max = tl.end;
    if (document.activeElement !== s) s.value = tl.t;
    $("timeline-label").textContent = `${fmt(tl.t, 1)} s of ${fmt(tl.start, 0)}–${fmt(tl.end, 0)} s`;
  }
  function onMessage(ev) {
    const msg = JSON.parse(ev.data);
    switch (msg.type) {
      case "map":
        P.live = msg.live;
        $("conn").textContent = P.live ? "live" : "replay";
        // A replay shows a recorded flight: no command controls.
        document.body.classList.toggle("replay", !P.live);
        if (!P.map) { P.map = msg.map; drawMap(); fitView(); }
        break;
      case "snapshot":
        P.trails = {};
        for (const k in trailLines) trailLines[k].setAttribute("points", "");
        for (const k in msg.trails) P.trails[k] = msg.trails[k];
        P.trailS = msg.trail_s; P.historyS = msg.history_s;
        P.visibility = msg.visibility;
        if (msg.timeline) showTimeline(msg.timeline);
        if (msg.plan && msg.plan.plan) onPlan(msg.plan); else { P.plan = null; drawPlan(); }
        onState(msg.state);
        if (!P.fitted) { P.fitted = true; fitView(); }
        break;
      case "state": onState(msg); break;
      case "plan": onPlan(msg); break;
    }
  }
  let backoff = 500;
  function connect() {
    if (!token) { askToken(); return; }
    const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws";
    // The token travels as a subprotocol: a browser cannot set a header on a WebSocket.
    const ws = new WebSocket(url, ["persense.v1", "persense.token." + token]);
    let opened = false;
    ws.onopen = () => {
      opened = true; backoff = 500; P.connected = true;
      $("conn").textContent = "connected"; $("conn").className = "badge on";
    };
    ws.onmessage = onMessage;
    ws.onclose = () => {
      P.connected = false;
      $("conn").textContent = opened ? "reconnecting" : "cannot connect (token?)";
      $("conn").className = "badge off";
      setTimeout(connect, backoff);
      backoff = Math.min(backoff * 2, 8000);
      if (!opened && backoff >= 4000) askToken();
    };
  }
  function askToken() {
    $("login").hidden = false;
    $("login-token").focus();
  }
  $("login-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    token = $("login-token").value.trim();
    sessionStorage.setItem("persense.token", token);
    $("login").hidden = true;
    backoff = 500;
  });
  if (token) connect(); else { askToken(); setTimeout(function wait() { token ? connect() : setTimeout(wait, 300); }, 300); }
})();
