// The DUCF dashboard page: draws the state that /ws pushes (deploy/dashboard/feed.py, Feed.state).
// Plain JavaScript and canvas, no library: the page must work on a machine with no internet.
"use strict";

const COLOURS = { rule: "#4c78a8", model: "#2e9d4e", fallback: "#f08a24", hit: "#d62728" };
const SERIES = ["#4c78a8", "#f58518", "#54a24b", "#e45756", "#72b7b2", "#b279a2", "#ff9da6", "#9d755d", "#bab0ac", "#eeca3b"];
const CANVAS_PX = 600; // drawing resolution of each intersection (shown at the cell's width)
const MIN_MARK_PX = 12; // a 2 m vehicle is ~3.5 px at this scale: marks are drawn at least this long (positions stay to scale)

// What the browser test and anyone curious can read: frames drawn and, per intersection, the vehicles.
window.ducfView = { frames: 0, states: 0, intersections: {}, round: null, lossPoints: 0, errors: [] };

let geometry = null;
let last = null;
let lastAt = 0;

function fmtInt(n) { return n == null ? "–" : Number(n).toLocaleString("en-US"); }
function fmtBytes(n) {
  if (n == null) return "–";
  const units = ["B", "kB", "MB", "GB"];
  let i = 0;
  while (n >= 1000 && i < units.length - 1) { n /= 1000; i++; }
  return `${n.toFixed(i ? 1 : 0)} ${units[i]}`;
}
function el(tag, attrs = {}, text = "") {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
}
function fillTable(id, rows) {
  const body = document.querySelector(`#${id} tbody`);
  body.replaceChildren(...rows.map(cells => {
    const tr = el("tr");
    for (const c of cells) {
      const td = typeof c === "object" && c !== null ? el("td", { class: c.cls || "" }, c.text) : el("td", {}, String(c));
      tr.appendChild(td);
    }
    return tr;
  }));
}

// ------------------------------------------------------------------ intersections
function intersectionCell(x) {
  let cell = document.querySelector(`.xs[data-intersection="${x}"]`);
  if (cell) return cell;
  cell = el("div", { class: "xs", "data-intersection": x });
  const h = el("h3");
  h.append(el("b", {}, `intersection ${x}`), el("span", { class: "clock" }));
  const canvas = el("canvas", { width: CANVAS_PX, height: CANVAS_PX, "data-intersection": x, "data-vehicles": "0", "data-frame": "0" });
  cell.append(h, canvas, el("div", { class: "facts" }));
  const grid = document.getElementById("intersections");
  const after = [...grid.children].find(c => c.dataset.intersection > x);
  grid.insertBefore(cell, after || null);
  return cell;
}

function drawIntersection(canvas, snap) {
  const ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height;
  const L = snap.lane_length, o = snap.conflict_offset;
  const s = W / (2 * (L + 4 * o)); // px per metre: the whole controlled path fits
  const px = (x, y) => [W / 2 + x * s, H / 2 - y * s];
  ctx.clearRect(0, 0, W, H);
  ctx.fillStyle = "#e9ecef";
  ctx.fillRect(0, 0, W, H);
  // roads: one lane each way at ±offset from the centre line
  ctx.fillStyle = "#c5cad3";
  ctx.fillRect(W / 2 - 2 * o * s, 0, 4 * o * s, H);
  ctx.fillRect(0, H / 2 - 2 * o * s, W, 4 * o * s);
  ctx.strokeStyle = "#fff";
  ctx.setLineDash([8, 8]);
  ctx.lineWidth = 1.5;
  ctx.beginPath();
  ctx.moveTo(W / 2, 0); ctx.lineTo(W / 2, H); ctx.moveTo(0, H / 2); ctx.lineTo(W, H / 2);
  ctx.stroke();
  ctx.setLineDash([]);
  // the controlled zone's entries (lane_length from the centre) and the conflict points
  ctx.strokeStyle = "#8a93a3";
  for (const lane of geometry.lanes) {
    const [ex, ey] = px(lane.ax * L + lane.bx * o, lane.ay * L + lane.by * o);
    const nx = lane.ay, ny = -lane.ax; // across the lane
    ctx.beginPath();
    ctx.moveTo(ex - nx * 2 * o * s, ey + ny * 2 * o * s); ctx.lineTo(ex + nx * 2 * o * s, ey - ny * 2 * o * s);
    ctx.stroke();
  }
  ctx.fillStyle = "#8a93a3";
  for (const [cx, cy] of [[o, o], [o, -o], [-o, o], [-o, -o]]) {
    const [qx, qy] = px(cx, cy);
    ctx.beginPath(); ctx.arc(qx, qy, 3, 0, 2 * Math.PI); ctx.fill();
  }
  // vehicles: [id, lane, driver, collided, position, velocity]
  const len = Math.max(2 * s, MIN_MARK_PX), wid = Math.max(1.8 * s, MIN_MARK_PX * 0.7);
  for (const [, laneIndex, driver, collided, position] of snap.vehicles) {
    const lane = geometry.lanes[laneIndex];
    const [vx, vy] = px(lane.ax * position + lane.bx * o, lane.ay * position + lane.by * o);
    const angle = Math.atan2(lane.ay, -lane.ax); // heading: towards decreasing position, canvas y down
    ctx.save();
    ctx.translate(vx, vy);
    ctx.rotate(angle);
    ctx.fillStyle = COLOURS[driver] || "#555";
    ctx.fillRect(-len / 2, -wid / 2, len, wid);
    ctx.restore();
    if (collided) {
      ctx.strokeStyle = COLOURS.hit;
      ctx.lineWidth = 2.5;
      ctx.beginPath(); ctx.arc(vx, vy, len, 0, 2 * Math.PI); ctx.stroke();
      ctx.lineWidth = 1.5;
    }
  }
  ctx.fillStyle = "#4a5263";
  ctx.font = "20px system-ui, sans-serif";
  ctx.fillText(`${snap.vehicles.length} vehicles`, 12, 28);
  ctx.fillText("50 m", 12, H - 24);
  ctx.fillRect(12, H - 16, 50 * s, 4);
}

function renderIntersections(state) {
  for (const [x, v] of Object.entries(state.intersections)) {
    const cell = intersectionCell(x);
    const canvas = cell.querySelector("canvas");
    const snap = v.snapshot;
    const seen = window.ducfView.intersections[x] || { frames: 0 };
    if (snap && geometry) {
      drawIntersection(canvas, snap);
      seen.frames += 1;
      seen.vehicles = snap.vehicles.length;
      seen.simTime = snap.sim_time;
      seen.positions = snap.vehicles.map(r => [r[0], r[4]]);
      seen.drivers = snap.vehicles.reduce((acc, r) => { acc[r[2]] = (acc[r[2]] || 0) + 1; return acc; }, {});
      canvas.dataset.vehicles = String(snap.vehicles.length);
      canvas.dataset.simTime = String(snap.sim_time);
      canvas.dataset.frame = String(seen.frames);
      cell.querySelector(".clock").textContent = `t = ${snap.sim_time.toFixed(1)} s · episode ${snap.episode}`;
    }
    window.ducfView.intersections[x] = seen;
    const share = v.discarded_share == null ? "–" : `${(100 * v.discarded_share).toFixed(1)} %`;
    const hits = snap ? snap.collided_total : "–";
    const th = v.threshold == null ? "none" : v.threshold.toExponential(2);
    cell.querySelector(".facts").textContent =
      `collided this episode ${hits} · discarded ${share} · Th ${th} · edge model v${v.model_version ?? "–"} · global v${snap ? snap.global_version : "–"}`;
  }
}

// ------------------------------------------------------------------ federation
function renderFederation(state) {
  const f = state.federation;
  document.getElementById("run-id").textContent = f.run_id || "–";
  document.getElementById("strategy").textContent = f.strategy || "–";
  document.getElementById("round").textContent = f.round == null ? "–" : String(f.round);
  document.getElementById("global-version").textContent = f.global_version == null ? "–" : `v${f.global_version}`;
  window.ducfView.round = f.round;
  const trainers = [...new Set([...f.trainers, ...f.updates_in])].sort();
  document.getElementById("trainers").replaceChildren(...trainers.map(t =>
    el("span", { class: f.updates_in.includes(t) ? "chip in" : "chip", "data-trainer": t }, `${t} ${f.updates_in.includes(t) ? "✓ sent" : "…"}`)));
  drawLosses(f.losses);
}

function updateDeadline() {
  const node = document.getElementById("deadline");
  if (!last || last.federation.round_started == null) { node.textContent = "–"; return; }
  const f = last.federation;
  const serverNow = last.now + (performance.now() - lastAt) / 1000;
  const left = f.round_started + f.deadline_s - serverNow;
  const allIn = f.trainers.length > 0 && f.trainers.every(t => f.updates_in.includes(t));
  node.textContent = allIn ? "all in" : left > 0 ? `${left.toFixed(0)} s left` : "passed";
}

function drawLosses(losses) {
  const canvas = document.getElementById("loss-chart");
  const ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, pad = { l: 52, r: 70, t: 10, b: 28 };
  ctx.clearRect(0, 0, W, H);
  const rounds = Object.keys(losses).map(Number).sort((a, b) => a - b);
  const trainers = [...new Set(rounds.flatMap(r => Object.keys(losses[r])))].sort();
  const values = rounds.flatMap(r => Object.values(losses[r])).filter(v => v > 0);
  let points = 0;
  ctx.fillStyle = "#6b7385";
  ctx.font = "11px system-ui, sans-serif";
  if (!values.length) {
    ctx.fillText("no update yet", pad.l, H / 2);
    canvas.dataset.points = "0";
    window.ducfView.lossPoints = 0;
    return;
  }
  let lo = Math.log10(Math.min(...values)), hi = Math.log10(Math.max(...values));
  if (hi - lo < 0.5) { lo -= 0.25; hi += 0.25; }
  const r0 = rounds[0], r1 = Math.max(rounds[rounds.length - 1], r0 + 1);
  const X = r => pad.l + (r - r0) / (r1 - r0) * (W - pad.l - pad.r);
  const Y = v => pad.t + (hi - Math.log10(v)) / (hi - lo) * (H - pad.t - pad.b);
  ctx.strokeStyle = "#dde1e8";
  for (let e = Math.ceil(lo); e <= Math.floor(hi); e++) {
    ctx.beginPath(); ctx.moveTo(pad.l, Y(10 ** e)); ctx.lineTo(W - pad.r, Y(10 ** e)); ctx.stroke();
    ctx.fillText(`1e${e}`, 8, Y(10 ** e) + 4);
  }
  ctx.fillText(`round ${r0}`, pad.l, H - 8);
  ctx.fillText(`round ${r1}`, W - pad.r - 44, H - 8);
  trainers.forEach((t, i) => {
    ctx.strokeStyle = ctx.fillStyle = SERIES[i % SERIES.length];
    ctx.lineWidth = 2;
    ctx.beginPath();
    let started = false;
    for (const r of rounds) {
      const v = losses[r][t];
      if (!(v > 0)) continue;
      points++;
      if (started) ctx.lineTo(X(r), Y(v)); else { ctx.moveTo(X(r), Y(v)); started = true; }
    }
    ctx.stroke();
    for (const r of rounds) {
      const v = losses[r][t];
      if (v > 0) { ctx.beginPath(); ctx.arc(X(r), Y(v), 2.5, 0, 2 * Math.PI); ctx.fill(); }
    }
    ctx.fillText(t, W - pad.r + 8, pad.t + 14 * (i + 1));
  });
  ctx.fillStyle = "#6b7385";
  canvas.dataset.points = String(points);
  window.ducfView.lossPoints = points;
}

// ------------------------------------------------------------------ traffic and nodes
function renderTraffic(state) {
  const t = state.traffic;
  const rows = t.by_kind.map(v => [`${v.link} ${v.kind}`, fmtInt(v.messages), fmtBytes(v.bytes)]);
  const exp = Object.values(t.experience_from_clocks);
  if (!t.watch_experience && exp.length) {
    rows.unshift(["VI->ET experience (interactors' counters)", fmtInt(exp.reduce((a, v) => a + v.messages, 0)),
                  fmtBytes(exp.reduce((a, v) => a + v.bytes, 0))]);
  }
  fillTable("links", rows);
  document.getElementById("links-note").textContent = t.watch_experience
    ? "as received by this dashboard (experience included)"
    : "as received by this dashboard; experience is not subscribed (it would cross site routers): its row comes from the interactors' clocks";
  fillTable("saving", Object.entries(state.intersections).filter(([, v]) => v.clock).map(([x, v]) => [
    x, fmtInt(v.clock.generated), fmtInt(v.clock.uploaded),
    v.discarded_share == null ? "–" : `${(100 * v.discarded_share).toFixed(1)} %`]));
  const refusals = [];
  for (const [who, counts] of Object.entries(t.refusals)) {
    for (const [label, n] of Object.entries(counts)) if (n) refusals.push([who, label, fmtInt(n)]);
  }
  fillTable("refusals", refusals.length ? refusals : [["–", "none", "0"]]);
}

function renderNodes(state) {
  document.getElementById("live-count").textContent = String(state.live_nodes);
  fillTable("node-table", state.nodes.map(n => [n.role, n.id, { text: n.alive ? "alive" : "gone", cls: n.alive ? "up" : "dead" },
                                                 String(n.restarts)]));
}

// ------------------------------------------------------------------ the live feed
function render(state) {
  last = state;
  lastAt = performance.now();
  window.ducfView.states += 1;
  renderIntersections(state);
  renderFederation(state);
  renderTraffic(state);
  renderNodes(state);
  updateDeadline();
  window.ducfView.frames += 1;
}

function connect() {
  const status = document.getElementById("link-status");
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.onopen = () => { status.textContent = "live"; status.className = "pill on"; };
  ws.onmessage = ev => render(JSON.parse(ev.data));
  ws.onclose = () => { status.textContent = "reconnecting…"; status.className = "pill off"; setTimeout(connect, 1000); };
}

fetch("/api/geometry").then(r => r.json()).then(g => { geometry = g; connect(); });
setInterval(updateDeadline, 500);
