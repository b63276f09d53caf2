// MOPP live page: plain JS + SVG, no dependencies. Read-only: it only GETs from the mopp web server.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf",
                 "#bcbd22", "#7f7f7f"];
const state = { graph: null, positions: new Map(), picks: [], plan: null, unit: 1, sticky: null, hl: null };
const $ = (id) => document.getElementById(id);

function el(name, attrs, parent) {
  const node = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
  if (parent) parent.appendChild(node);
  return node;
}

// Map metres -> SVG: x stays x (right), the camera's forward z points up the screen.
const toSvg = (p) => [p[0], -p[2]];

function itemPosition(item) {
  if (Array.isArray(item.position)) return item.position.length >= 3 ? item.position : [item.position[0], 0, item.position[1]];
  if (typeof item.x === "number" && typeof item.z === "number") return [item.x, item.y || 0, item.z];
  return null;
}

function layer(graph, name) {
  const value = graph[name] !== undefined ? graph[name] : (graph.layers || {})[name];
  return Array.isArray(value) ? value.filter((v) => v && typeof v === "object") : [];
}

function drawGraph(graph) {
  state.graph = graph;
  state.positions = new Map((graph.nodes || []).map((n) => [n.id, n.position]));
  const pts = [...state.positions.values()].map(toSvg);
  const vehicles = layer(graph, "vehicles");
  // The planner's place layer: {nodes: [{id, position, keyframe, keyframes}], edges: [{a, b, kind, costs}], ...}
  const placeLayer = graph.places && !Array.isArray(graph.places) ? graph.places : null;
  const places = placeLayer ? (placeLayer.nodes || []) : layer(graph, "places");
  const segments = placeLayer ? (placeLayer.edges || []) : layer(graph, "segments");
  for (const v of [...vehicles, ...places]) { const p = itemPosition(v); if (p) pts.push(toSvg(p)); }
  $("graph-info").textContent = `map v${graph.version}: ${(graph.nodes || []).length} keyframes, ` +
    `${(graph.edges || []).length} edges` + (placeLayer ? `, ${places.length} places` : "") +
    (vehicles.length ? `, ${vehicles.length} vehicles` : "");
  for (const id of ["layer-edges", "layer-nodes", "layer-vehicles", "layer-places", "layer-segments", "layer-compass"]) $(id).replaceChildren();
  if (!pts.length) return;
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const span = Math.max(x1 - x0, y1 - y0, 1), pad = span * 0.05;
  state.unit = span / 250;
  $("map").setAttribute("viewBox", `${x0 - pad} ${y0 - pad} ${x1 - x0 + 2 * pad} ${y1 - y0 + 2 * pad}`);
  drawCompass(graph.georeference, x0 - pad, y1 + pad, span);
  for (const e of graph.edges || []) {
    const a = state.positions.get(e.a), b = state.positions.get(e.b);
    if (!a || !b) continue;
    const [ax, ay] = toSvg(a), [bx, by] = toSvg(b);
    el("line", { x1: ax, y1: ay, x2: bx, y2: by, class: `edge ${e.kind}${e.counts_known === false ? " pending" : ""}` },
       $("layer-edges"));
  }
  // Dense maps (thousands of keyframes a metre or two apart) get smaller dots, so routes stay visible.
  const nodeRadius = state.unit * (state.positions.size > 500 ? 0.6 : 1.6);
  for (const [id, p] of state.positions) {
    const [x, y] = toSvg(p);
    const c = el("circle", { cx: x, cy: y, r: nodeRadius, class: "node", "data-id": id }, $("layer-nodes"));
    el("title", {}, c).textContent = `keyframe ${id}`;
  }
  const placeAt = new Map();
  for (const p of places) {
    const q = itemPosition(p); if (!q) continue;
    placeAt.set(p.id, q);
    const [x, y] = toSvg(q);
    el("circle", { cx: x, cy: y, r: state.unit * (places.length > 300 ? 0.8 : 1.5), class: "place" }, $("layer-places"));
  }
  for (const s of segments) {
    const a = placeAt.get(s.a), b = placeAt.get(s.b);
    if (!a || !b) continue;
    el("line", { x1: toSvg(a)[0], y1: toSvg(a)[1], x2: toSvg(b)[0], y2: toSvg(b)[1],
                 class: `segment ${s.kind || ""}` }, $("layer-segments"));
  }
  for (const v of vehicles) {
    const q = itemPosition(v); if (!q) continue;
    const [x, y] = toSvg(q), s = state.unit * 3;
    const r = el("rect", { x: x - s / 2, y: y - s / 2, width: s, height: s, class: `vehicle ${v.class || ""}` },
                 $("layer-vehicles"));
    el("title", {}, r).textContent = `${v.class || "vehicle"} ${v.id ?? ""}`;
  }
  drawEnds();
  if (state.plan) drawPaths(state.plan);
}

// A scale bar (SVG units are map metres) in the lower left corner, and where the map is georeferenced
// (mopp/graph's georeference, fitted to GNSS fixes; docs/georeference.md) an arrow to true north.
function drawCompass(georeference, left, bottom, span) {
  const layer = $("layer-compass"), u = state.unit;
  const nice = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000].filter((m) => m <= span / 4).pop() || 1;
  const x = left + 6 * u, y = bottom - 6 * u;
  el("line", { x1: x, y1: y, x2: x + nice, y2: y, class: "scale-bar" }, layer);
  for (const end of [x, x + nice]) el("line", { x1: end, y1: y - 1.5 * u, x2: end, y2: y + 1.5 * u, class: "scale-bar" }, layer);
  const label = el("text", { x: x + nice / 2, y: y - 2.5 * u, "font-size": 5 * u, class: "scale-label" }, layer);
  label.textContent = nice >= 1000 ? `${nice / 1000} km` : `${nice} m`;
  if (!georeference || typeof georeference.heading !== "number") return;
  // North in map (x, z): heading h is the first camera's bearing clockwise from north, so north is
  // (-sin h, cos h); on screen z points up, hence the minus on the second coordinate.
  const h = georeference.heading * Math.PI / 180, len = 12 * u;
  const cx = x + nice + 14 * u, cy = y - len / 2, dx = -Math.sin(h), dy = -Math.cos(h);
  const arrow = el("line", { x1: cx - dx * len / 2, y1: cy - dy * len / 2, x2: cx + dx * len / 2,
                             y2: cy + dy * len / 2, class: "north-arrow" }, layer);
  el("title", {}, arrow).textContent = `true north (the map's datum fitted on ${georeference.pairs} keyframes ` +
    `with a GNSS fix, RMS ${georeference.rms_m} m)`;
  el("text", { x: cx + dx * (len / 2 + 4 * u), y: cy + dy * (len / 2 + 4 * u) + 2 * u, "font-size": 5 * u,
               class: "north-label" }, layer).textContent = "N";
}

function nearestNode(x, y) {
  let best = null, bestD = Infinity;
  for (const [id, p] of state.positions) {
    const [px, py] = toSvg(p), d = (px - x) ** 2 + (py - y) ** 2;
    if (d < bestD) { bestD = d; best = id; }
  }
  return best;
}

function drawEnds() {
  $("layer-ends").replaceChildren();
  state.picks.forEach((id, i) => {
    const p = state.positions.get(id); if (!p) return;
    const [x, y] = toSvg(p);
    el("circle", { cx: x, cy: y, r: state.unit * 4, class: `end ${i ? "goal" : "start"}` }, $("layer-ends"));
  });
}

function onMapClick(event) {
  if (!state.positions.size) return;
  const point = new DOMPoint(event.clientX, event.clientY).matrixTransform($("map").getScreenCTM().inverse());
  const id = nearestNode(point.x, point.y);
  state.picks = state.picks.length >= 2 ? [id] : [...state.picks, id];
  if (state.picks.length === 1) clearPlan();  // a new start: the old routes go (a big set is slow to repaint)
  drawEnds();
  if (state.picks.length === 2) requestPlan(state.picks[0], state.picks[1]);
  else $("plan-info").textContent = `start keyframe ${id}: now click a goal`;
}

function clearPlan() {
  state.plan = null;
  state.sticky = null;
  $("layer-paths").replaceChildren();
  $("routes").tHead.replaceChildren();
  $("routes").tBodies[0].replaceChildren();
  $("front").replaceChildren();
  delete $("plan-info").dataset.start;
  delete $("plan-info").dataset.goal;
  state.hl = null;
}

// The planner's own parameters (shared/plan.py): the layer to plan on and, optionally, thinning.
function planQuery(start, goal) {
  const query = new URLSearchParams({ start, goal, layer: $("plan-layer").value });
  if ($("plan-thin").value) query.set("thin", $("plan-thin").value);
  return query.toString();
}

async function requestPlan(start, goal) {
  $("plan-info").textContent = `asking the planner for ${start} → ${goal}…`;
  $("plan-info").className = "";
  let response, body;
  try {
    response = await fetch(`/api/plan?${planQuery(start, goal)}`);
    body = await response.json();
  } catch (error) {  // the mopp web process went away, or answered something that is not JSON
    $("plan-info").textContent = `no answer from the page's server (${error.message}); is mopp web running?`;
    $("plan-info").className = "error";
    return;
  }
  if (!response.ok) {
    $("plan-info").textContent = body.error || `error ${response.status}`;
    $("plan-info").className = "error";
    return;
  }
  state.plan = body;
  state.sticky = null;
  drawPlan(body);
}

const formatCost = (v) => (Number.isInteger(v) ? String(v) : v.toFixed(2));

function drawPlan(plan) {
  const paths = plan.paths || [];
  $("plan-info").textContent = `${paths.length} Pareto-optimal route(s) from ${plan.start} to ${plan.goal}` +
    ` on the ${plan.layer || "keyframes"} layer` +
    (plan.thinned_from != null ? ` (${paths.length} clearly different of ${plan.thinned_from})` : "") +
    ` (${plan.complete ? "complete" : "INCOMPLETE"}, ${plan.elapsed_ms} ms)` + (plan.reason ? `; ${plan.reason}` : "");
  $("plan-info").dataset.start = plan.start;
  $("plan-info").dataset.goal = plan.goal;
  const head = document.createElement("tr");
  for (const name of ["", "#", ...plan.objectives, "keyframes"]) {
    const th = document.createElement("th"); th.textContent = name; head.appendChild(th);
  }
  $("routes").tHead.replaceChildren(head);
  const rows = paths.map((path, i) => {
    const tr = document.createElement("tr");
    tr.dataset.index = i;
    tr.dataset.cost = JSON.stringify(path.cost);
    tr.dataset.nodes = JSON.stringify(path.nodes);
    const sw = document.createElement("td"); sw.className = "swatch";
    const box = document.createElement("span"); box.style.background = COLOURS[i % COLOURS.length];
    sw.appendChild(box); tr.appendChild(sw);
    for (const text of [String(i + 1), ...path.cost.map(formatCost), String(path.nodes.length)]) {
      const td = document.createElement("td"); td.textContent = text; tr.appendChild(td);
    }
    tr.addEventListener("mouseenter", () => highlight(i));
    tr.addEventListener("mouseleave", () => highlight(state.sticky));
    tr.addEventListener("click", () => { state.sticky = state.sticky === i ? null : i; highlight(state.sticky); });
    return tr;
  });
  $("routes").tBodies[0].replaceChildren(...rows);
  for (const [id, axis] of [["front-x", 0], ["front-y", 1]]) {
    const select = $(id), keep = select.value;
    select.replaceChildren(...plan.objectives.map((name, k) => new Option(name, k)));
    select.value = keep && Number(keep) < plan.objectives.length ? keep : Math.min(axis, plan.objectives.length - 1);
  }
  drawPaths(plan);
  drawFront(plan);
}

// Above this many routes the map's lines take no mouse events (hit-testing thousands of long polylines
// costs seconds per mouse move); the table and the front chart still highlight them.
const HOVERABLE_PATHS = 200;

function drawPaths(plan) {
  $("layer-paths").replaceChildren();
  $("layer-paths").style.pointerEvents = (plan.paths || []).length > HOVERABLE_PATHS ? "none" : "";
  $("layer-paths").classList.remove("dimmed");
  state.hl = null;
  (plan.paths || []).forEach((path, i) => {
    const pts = path.nodes.map((n) => state.positions.get(n)).filter(Boolean).map(toSvg);
    const line = el("polyline", { points: pts.map((p) => p.join(",")).join(" "), class: "path",
                                  stroke: COLOURS[i % COLOURS.length], "data-index": i }, $("layer-paths"));
    line.addEventListener("mouseenter", () => highlight(i));
    line.addEventListener("mouseleave", () => highlight(state.sticky));
  });
}

function drawFront(plan) {
  const svg = $("front"); svg.replaceChildren();
  const paths = plan.paths || [];
  if (!paths.length) return;
  const xi = Number($("front-x").value), yi = Number($("front-y").value);
  const [W, H, L, B] = [320, 220, 44, 30];
  const xs = paths.map((p) => p.cost[xi]), ys = paths.map((p) => p.cost[yi]);
  const scale = (v, lo, hi, a, b) => (hi > lo ? a + (b - a) * (v - lo) / (hi - lo) : (a + b) / 2);
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  el("line", { x1: L, y1: H - B, x2: W - 8, y2: H - B, class: "axis" }, svg);
  el("line", { x1: L, y1: 8, x2: L, y2: H - B, class: "axis" }, svg);
  const label = (text, x, y, anchor) => { const t = el("text", { x, y, "text-anchor": anchor, class: "axis-label" }, svg); t.textContent = text; };
  label(plan.objectives[xi], (L + W) / 2, H - 4, "middle");
  label(formatCost(x0), L, H - B + 13, "start"); label(formatCost(x1), W - 8, H - B + 13, "end");
  label(formatCost(y0), L - 4, H - B, "end"); label(formatCost(y1), L - 4, 14, "end");
  label(plan.objectives[yi], 4, 12, "start");
  paths.forEach((p, i) => {
    const c = el("circle", { cx: scale(p.cost[xi], x0, x1, L + 8, W - 16), cy: scale(p.cost[yi], y0, y1, H - B - 8, 16),
                             r: 5, fill: COLOURS[i % COLOURS.length], class: "front-point", "data-index": i }, svg);
    el("title", {}, c).textContent = `route ${i + 1}: ${p.cost.map(formatCost).join(", ")}`;
    c.addEventListener("mouseenter", () => highlight(i));
    c.addEventListener("mouseleave", () => highlight(state.sticky));
  });
}

// Touches only the elements of the route that gains or loses the highlight (a Pareto set may hold
// thousands of routes); the others are dimmed through one class on their group.
function highlight(index) {
  const on = index !== null && index !== undefined;
  if ((on ? index : null) === state.hl) return;
  const elements = (i) => document.querySelectorAll(
    `#layer-paths .path[data-index="${i}"], #front .front-point[data-index="${i}"], #routes tbody tr[data-index="${i}"]`);
  for (const node of state.hl === null ? [] : elements(state.hl)) node.classList.remove("hl");
  $("layer-paths").classList.toggle("dimmed", on);
  state.hl = on ? index : null;
  if (!on) return;
  for (const node of elements(index)) {
    node.classList.add("hl");
    // On top of the others (SVG paints in document order).
    if (node.tagName !== "TR") node.parentNode.appendChild(node);
  }
}

function drawStatus(status) {
  const items = (status.alive || []).map((name) => {
    const li = document.createElement("li");
    const counters = (status.stats[name] || {}).counters;
    const shown = counters ? Object.entries(counters).sort().map(([k, v]) => `${k}=${v}`).join(", ")
      : (status.stats_permitted ? "" : "counters not permitted for this user");
    li.innerHTML = `<span class="name"></span> <span class="counters"></span>`;
    li.querySelector(".name").textContent = name;
    li.querySelector(".counters").textContent = shown;
    li.dataset.service = name;
    return li;
  });
  if (!items.length) { const li = document.createElement("li"); li.textContent = "no MOPP service is alive"; items.push(li); }
  $("services").replaceChildren(...items);
}

function connect() {
  const socket = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  socket.onopen = () => { $("connection").textContent = "live"; $("connection").className = "on"; };
  socket.onclose = () => {
    $("connection").textContent = "disconnected, retrying…"; $("connection").className = "off";
    setTimeout(connect, 2000);
  };
  socket.onmessage = (event) => {
    const message = JSON.parse(event.data);
    if (message.type === "graph" && message.graph) drawGraph(message.graph);
    else if (message.type === "status") drawStatus(message);
  };
}

$("map").addEventListener("click", onMapClick);
for (const id of ["front-x", "front-y"]) $(id).addEventListener("change", () => state.plan && drawFront(state.plan));
connect();

// A new layer or thinning asks the shown plan again.
for (const id of ["plan-layer", "plan-thin"]) {
  $(id).addEventListener("change", () => { if (state.plan) requestPlan(state.plan.start, state.plan.goal); });
}
