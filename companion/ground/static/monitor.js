// swarm-monitor web view: polls /api/snapshot (~5 Hz) and redraws two SVG views and the table.
// Config frame: p = [x_north_m, y_east_m, alt_up_m]. Top view draws (x, y), side view (x, alt).
"use strict";
const NS = "http://www.w3.org/2000/svg";
const PERIOD_MS = 200;
const PAD = 30;
const LEADER_COLOUR = "#1f77b4";  // thesis figures: leader blue, followers red, green, ...
const COLOURS = ["#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2"];
const colourOf = {};
let bounds = null;  // per view {x0,x1,y0,y1}: only grows, so the picture does not jump
let polls = 0;

function colour(name, role) {
  if (role === "leader") return LEADER_COLOUR;
  if (!(name in colourOf)) colourOf[name] = COLOURS[Object.keys(colourOf).length % COLOURS.length];
  return colourOf[name];
}

function el(tag, attrs, text) {
  const e = document.createElementNS(NS, tag);
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  if (text !== undefined) e.textContent = text;
  return e;
}

function grow(b, u, v) {
  if (u === null || v === null || !isFinite(u) || !isFinite(v)) return;
  b.x0 = Math.min(b.x0, u - 1); b.x1 = Math.max(b.x1, u + 1);
  b.y0 = Math.min(b.y0, v - 1); b.y1 = Math.max(b.y1, v + 1);
}

function updateBounds(doc) {
  const fresh = { top: { x0: Infinity, x1: -Infinity, y0: Infinity, y1: -Infinity },
                  side: { x0: Infinity, x1: -Infinity, y0: 0, y1: -Infinity } };
  const add = (p) => { grow(fresh.top, p[0], p[1]); grow(fresh.side, p[0], p[2]); };
  for (const o of doc.obstacles) { add(o.min); add(o.max); }
  for (const v of doc.vehicles) {
    if (v.pos_cfg_m) add(v.pos_cfg_m);
    for (const p of v.trail) add(p);
    for (const p of v.plan_cfg_m) add(p);
  }
  for (const k of ["top", "side"]) {
    const f = fresh[k];
    if (!isFinite(f.x0)) continue;
    if (!bounds) bounds = {};
    const b = bounds[k];
    bounds[k] = b ? { x0: Math.min(b.x0, f.x0), x1: Math.max(b.x1, f.x1),
                      y0: Math.min(b.y0, f.y0), y1: Math.max(b.y1, f.y1) } : f;
  }
}

function projector(svg, b) {
  const w = svg.width.baseVal.value, h = svg.height.baseVal.value;
  const s = Math.min((w - 2 * PAD) / (b.x1 - b.x0), (h - 2 * PAD) / (b.y1 - b.y0));  // equal scale
  const ox = PAD + ((w - 2 * PAD) - s * (b.x1 - b.x0)) / 2, oy = PAD + ((h - 2 * PAD) - s * (b.y1 - b.y0)) / 2;
  return { s, px: (u) => ox + s * (u - b.x0), py: (v) => h - oy - s * (v - b.y0) };
}

function axes(svg, pr, b, xl, yl) {
  const g = el("g", { class: "axes", stroke: "#ddd", "stroke-width": 1 });
  const step = niceStep((b.x1 - b.x0) / 8);
  for (let u = Math.ceil(b.x0 / step) * step; u <= b.x1; u += step) {
    g.appendChild(el("line", { x1: pr.px(u), x2: pr.px(u), y1: pr.py(b.y0), y2: pr.py(b.y1) }));
    g.appendChild(el("text", { x: pr.px(u), y: pr.py(b.y0) + 12, fill: "#888", stroke: "none",
                               "font-size": 9, "text-anchor": "middle" }, u.toFixed(step < 1 ? 1 : 0)));
  }
  for (let v = Math.ceil(b.y0 / step) * step; v <= b.y1; v += step) {
    g.appendChild(el("line", { x1: pr.px(b.x0), x2: pr.px(b.x1), y1: pr.py(v), y2: pr.py(v) }));
    g.appendChild(el("text", { x: pr.px(b.x0) - 3, y: pr.py(v) + 3, fill: "#888", stroke: "none",
                               "font-size": 9, "text-anchor": "end" }, v.toFixed(step < 1 ? 1 : 0)));
  }
  g.appendChild(el("text", { x: pr.px(b.x1), y: pr.py(b.y0) + 24, fill: "#555", stroke: "none",
                             "font-size": 10, "text-anchor": "end" }, xl));
  g.appendChild(el("text", { x: 4, y: 12, fill: "#555", stroke: "none", "font-size": 10 }, yl));
  svg.appendChild(g);
}

function niceStep(raw) {
  const p = Math.pow(10, Math.floor(Math.log10(Math.max(raw, 1e-3))));
  for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
  return 10 * p;
}

function drawView(svg, doc, view) {
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  if (!bounds || !bounds[view]) return;
  const b = bounds[view], pr = projector(svg, b);
  const j = view === "top" ? 1 : 2;
  axes(svg, pr, b, "x north [m]", view === "top" ? "y east [m]" : "alt [m]");
  for (const o of doc.obstacles) {
    const x0 = pr.px(o.min[0]), x1 = pr.px(o.max[0]), y0 = pr.py(o.max[j]), y1 = pr.py(o.min[j]);
    svg.appendChild(el("rect", { class: "obstacle", "data-name": o.name, x: x0, y: y0, width: x1 - x0,
      height: y1 - y0, fill: o.known_to_leader ? "#999" : "#ff9800", "fill-opacity": 0.35, stroke: "#555" }));
  }
  const line = (pts) => pts.map((p) => pr.px(p[0]).toFixed(1) + "," + pr.py(p[j]).toFixed(1)).join(" ");
  for (const v of doc.vehicles) {
    const c = colour(v.name, v.role);
    if (v.trail.length > 1)
      svg.appendChild(el("polyline", { class: "trail", "data-vehicle": v.name, points: line(v.trail),
                                       fill: "none", stroke: c, "stroke-width": 1.5, "stroke-opacity": 0.6 }));
    if (v.plan_cfg_m.length > 1)
      svg.appendChild(el("polyline", { class: "plan", "data-vehicle": v.name, points: line(v.plan_cfg_m),
                                       fill: "none", stroke: c, "stroke-width": 1, "stroke-dasharray": "4 3" }));
  }
  for (const v of doc.vehicles) {
    if (!v.pos_cfg_m) continue;
    const bad = v.health === "lost" || v.health === "stale";
    const cx = pr.px(v.pos_cfg_m[0]), cy = pr.py(v.pos_cfg_m[j]);
    svg.appendChild(el("circle", { class: "veh " + v.health, "data-vehicle": v.name, "data-view": view,
      "data-x": v.pos_cfg_m[0], "data-y": v.pos_cfg_m[j], cx: cx.toFixed(2), cy: cy.toFixed(2), r: 6,
      fill: bad ? "#fff" : colour(v.name, v.role), stroke: bad ? "#c62828" : "#222", "stroke-width": bad ? 2.5 : 1 }));
    svg.appendChild(el("text", { x: cx + 8, y: cy - 6, "font-size": 11, fill: bad ? "#c62828" : "#222" },
                       v.name + (bad ? " " + v.health.toUpperCase() : "")));
  }
}

const fmt = (x, d) => (x === null || x === undefined ? "-" : Number(x).toFixed(d));

function drawTable(doc) {
  const tb = document.querySelector("#status tbody");
  tb.innerHTML = "";
  for (const v of doc.vehicles) {
    const tr = document.createElement("tr");
    tr.className = v.health;
    tr.dataset.vehicle = v.name;
    const p = v.pos_cfg_m || [null, null, null];
    const cells = [v.name, v.health.toUpperCase(), v.role || "-", v.mode || "-",
      v.armed === null ? "-" : (v.armed ? "yes" : "no"), fmt(v.link_age_s, 2), fmt(v.state_age_s, 2),
      fmt(p[0], 2), fmt(p[1], 2), fmt(p[2], 2), fmt(v.slot_error_m, 2), fmt(v.plan_age_s, 1),
      fmt(v.solve_ms, 0), v.solve_status || "-", v.failsafe || "-", v.phase || "-", v.reasons.join(", ")];
    cells.forEach((t, i) => {
      const td = document.createElement("td");
      td.textContent = t;
      if (i === 0) td.className = "name";
      if (i === 1) td.className = "health";
      tr.appendChild(td);
    });
    tb.appendChild(tr);
  }
}

async function poll() {
  const started = performance.now();
  try {
    const r = await fetch("api/snapshot", { cache: "no-store" });
    if (!r.ok) throw new Error("HTTP " + r.status);
    const doc = await r.json();
    polls += 1;
    document.getElementById("fleet").textContent = "- fleet " + doc.fleet + (doc.scenario ? " - " + doc.scenario : "");
    const c = doc.counts;
    document.getElementById("meta").innerHTML = "";
    document.getElementById("meta").textContent = doc.vehicles.length + " vehicle(s): " + c.ok + " ok, " + c.warn +
      " warn, " + c.stale + " stale, " + c.lost + " lost; stale after " + doc.stale_s + " s; poll " + polls;
    document.body.dataset.polls = polls;
    updateBounds(doc);
    drawView(document.getElementById("top"), doc, "top");
    drawView(document.getElementById("side"), doc, "side");
    drawTable(doc);
  } catch (e) {
    document.getElementById("meta").textContent = "no data: " + e;
  }
  setTimeout(poll, Math.max(0, PERIOD_MS - (performance.now() - started)));  // ~5 Hz, not 5 Hz minus the fetch
}
poll();
