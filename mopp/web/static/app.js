// MOPP live page: plain JS + SVG, no dependencies. Read-only: it only GETs from the mopp web server.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
// Routes take the Okabe-Ito colours (told apart with the common colour-vision deficiencies; yellow and black
// left out: too faint on white, and black is the markers'). Everything else on the map is grey, black or
// white and is told apart by its shape, so no marker shares a colour with a route.
const COLOURS = ["#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00"];
// Landmark classes and their symbols; a class not listed gets the diamond.
const SYMBOLS = { car: "square", truck: "triangle", bus: "pentagon", person: "circle", bicycle: "cross",
                  motorcycle: "cross" };
const shapeOf = (cls) => (Object.hasOwn(SYMBOLS, cls) ? SYMBOLS[cls] : "diamond");  // a class is bus input
const EDGE_KINDS = { odometry: "driven (odometry)", loop: "loop closure", proximity: "nearby, not driven",
                     closest: "closest link" };
const state = { graph: null, positions: new Map(), picks: [], plan: null, unit: 1, sticky: null, hl: null,
                pose: null, cameraIndex: null };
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
  for (const id of ["layer-edges", "layer-nodes", "layer-vehicles", "layer-places", "layer-segments"]) $(id).replaceChildren();
  if (!pts.length) { drawLegend(graph, []); return; }
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const span = Math.max(x1 - x0, y1 - y0, 1), pad = span * 0.05;
  state.unit = span / 250;
  $("map").setAttribute("viewBox", `${x0 - pad} ${y0 - pad} ${x1 - x0 + 2 * pad} ${y1 - y0 + 2 * pad}`);
  for (const e of graph.edges || []) {
    const a = state.positions.get(e.a), b = state.positions.get(e.b);
    if (!a || !b) continue;
    const [ax, ay] = toSvg(a), [bx, by] = toSvg(b);
    el("line", { x1: ax, y1: ay, x2: bx, y2: by, class: `edge ${e.kind}${e.counts_known === false ? " pending" : ""}`,
                 "data-kind": e.kind }, $("layer-edges"));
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
    const [x, y] = toSvg(q);
    const mark = symbol(shapeOf(v.class), x, y, state.unit * 5, $("layer-vehicles"));
    mark.setAttribute("class", `vehicle ${shapeOf(v.class)}`);
    mark.dataset.class = v.class || "";
    el("title", {}, mark).textContent = `${v.class || "landmark"} ${v.id ?? ""}` +
      (v.sightings ? ` (seen ${v.sightings} times)` : "");
  }
  drawEnds();
  drawPose();
  drawLegend(graph, vehicles);
  drawCompass();
  if (state.plan) drawPaths(state.plan);
}

// One landmark symbol of size s (map metres) centred on (x, y).
function symbol(shape, x, y, s, parent) {
  const h = s / 2;
  const polygon = (pts) => el("polygon", { points: pts.map(([px, py]) => `${x + px * h},${y + py * h}`).join(" ") }, parent);
  if (shape === "square") return el("rect", { x: x - h * 0.8, y: y - h * 0.8, width: 1.6 * h, height: 1.6 * h }, parent);
  if (shape === "triangle") return polygon([[0, -1], [0.95, 0.75], [-0.95, 0.75]]);
  if (shape === "circle") return el("circle", { cx: x, cy: y, r: h * 0.85 }, parent);
  if (shape === "pentagon") return polygon([0, 1, 2, 3, 4].map((k) => [Math.sin(k * 1.2566), -Math.cos(k * 1.2566)]));
  if (shape === "cross") {
    const t = 0.3;
    return polygon([[-t, -1], [t, -1], [t, -t], [1, -t], [1, t], [t, t], [t, 1], [-t, 1], [-t, t], [-1, t], [-1, -t], [-t, -t]]);
  }
  return polygon([[0, -1], [1, 0], [0, 1], [-1, 0]]);  // diamond
}

// The legend: what every mark on the map means, only the kinds this map has (plus the plan's marks).
function drawLegend(graph, vehicles) {
  const entries = [];
  const swatch = (draw) => {
    const svg = document.createElementNS(SVG, "svg");
    svg.setAttribute("viewBox", "-10 -10 20 20"); svg.setAttribute("width", "20"); svg.setAttribute("height", "20");
    draw(svg); return svg;
  };
  const add = (key, label, draw) => entries.push({ key, label, draw });
  if ((graph.nodes || []).length) add("keyframe", "keyframe (camera position)", (g) => el("circle", { r: 2.5, class: "node" }, g));
  const kinds = new Set((graph.edges || []).map((e) => e.kind));
  for (const [kind, label] of Object.entries(EDGE_KINDS)) {
    if (kinds.has(kind)) add(`edge-${kind}`, label, (g) => el("line", { x1: -9, y1: 0, x2: 9, y2: 0, class: `edge ${kind}` }, g));
  }
  if ((graph.edges || []).some((e) => e.counts_known === false)) {
    add("edge-pending", "not counted yet", (g) => el("line", { x1: -9, y1: 0, x2: 9, y2: 0, class: "edge pending" }, g));
  }
  if ($("layer-places").childElementCount) add("place", "place (junction or stretch)", (g) => el("circle", { r: 5, class: "place" }, g));
  if ($("layer-segments").childElementCount) add("segment", "road segment between places", (g) => el("line", { x1: -9, y1: 0, x2: 9, y2: 0, class: "segment" }, g));
  const classes = [...new Set(vehicles.map((v) => v.class || "landmark"))].sort();
  for (const cls of classes) {
    const shape = shapeOf(cls), n = vehicles.filter((v) => (v.class || "landmark") === cls).length;
    add(`landmark-${cls}`, `${cls} (${n} counted once)`, (g) => symbol(shape, 0, 0, 14, g).setAttribute("class", `vehicle ${shape}`));
  }
  add("pose", "vehicle now (and its heading)", (g) => drawPoseMark(g, 0, 0, [0, 1], 4));
  add("start", "start (first click)", (g) => drawEnd(g, 0, 0, 8, "start"));
  add("goal", "goal (second click)", (g) => drawEnd(g, 0, 0, 8, "goal"));
  add("routes", "Pareto routes (colours as in the table)", (g) => COLOURS.slice(0, 3).forEach((c, i) =>
    el("line", { x1: -9, y1: -5 + 5 * i, x2: 9, y2: -5 + 5 * i, stroke: c, class: "path" }, g)));
  $("legend").replaceChildren(...entries.map(({ key, label, draw }) => {
    const row = document.createElement("div"); row.className = "entry"; row.dataset.key = key;
    const text = document.createElement("span"); text.textContent = label;
    row.append(swatch(draw), text); return row;
  }));
  const units = document.createElement("div"); units.className = "units";
  units.textContent = graph.georeference ? "map metres; north from the GNSS fit" :
    "map metres: x right, the first camera's forward (z) up; no GNSS, so no north";
  $("legend").appendChild(units);
}

// A scale bar and, where the map is georeferenced (mopp/graph's georeference, fitted to GNSS fixes;
// docs/georeference.md), an arrow to true north, both in screen pixels on their own overlay: the bar's
// length is a round number of metres that spans about 80-160 pixels at the map's current scale.
function drawCompass() {
  const overlay = $("compass"); overlay.replaceChildren();
  const ctm = $("map").getScreenCTM();
  if (!ctm || !state.positions.size) return;
  const pxPerMetre = Math.hypot(ctm.a, ctm.b);
  if (!(pxPerMetre > 0)) return;
  const nice = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000]
    .find((m) => m * pxPerMetre >= 80) || 50000;
  const length = nice * pxPerMetre, x = 16, y = overlay.clientHeight - 18;
  const bar = el("g", { id: "scale-bar", "data-metres": nice, "data-pixels": length.toFixed(1) }, overlay);
  el("rect", { x: x - 6, y: y - 22, width: length + 12, height: 30, class: "compass-back" }, bar);
  el("line", { x1: x, y1: y, x2: x + length, y2: y, class: "scale-bar" }, bar);
  for (const end of [x, x + length / 2, x + length]) {
    el("line", { x1: end, y1: y - (end === x + length / 2 ? 3 : 6), x2: end, y2: y + 3, class: "scale-bar" }, bar);
  }
  el("text", { x: x + length / 2, y: y - 8, class: "scale-label" }, bar).textContent =
    nice >= 1000 ? `${nice / 1000} km` : `${nice} m`;
  const georeference = state.graph && state.graph.georeference;
  if (!georeference || typeof georeference.heading !== "number") return;
  // North in map (x, z): heading h is the first camera's bearing clockwise from north, so north is
  // (-sin h, cos h); on screen z points up, hence the minus on the second coordinate.
  const h = georeference.heading * Math.PI / 180, dx = -Math.sin(h), dy = -Math.cos(h);
  const cx = x + length + 44, cy = y - 14, len = 34;
  const north = el("g", { id: "north-arrow", "data-dx": dx.toFixed(4), "data-dy": dy.toFixed(4) }, overlay);
  el("circle", { cx, cy, r: len / 2 + 9, class: "compass-back" }, north);
  const tip = [cx + dx * len / 2, cy + dy * len / 2], tail = [cx - dx * len / 2, cy - dy * len / 2];
  const side = [-dy * 6, dx * 6];
  el("line", { x1: tail[0], y1: tail[1], x2: tip[0], y2: tip[1], class: "north-arrow" }, north);
  el("polygon", { points: `${tip[0]},${tip[1]} ${tip[0] - dx * 10 + side[0]},${tip[1] - dy * 10 + side[1]} ` +
                          `${tip[0] - dx * 10 - side[0]},${tip[1] - dy * 10 - side[1]}`, class: "north-head" }, north);
  el("text", { x: cx + dx * (len / 2 + 2) - dy * 12, y: cy + dy * (len / 2 + 2) + dx * 12 + 4, class: "north-label" },
     north).textContent = "N";
  el("title", {}, north).textContent = `true north (the map's datum fitted on ${georeference.pairs} keyframes ` +
    `with a GNSS fix, RMS ${georeference.rms_m} m)`;
}

// The vehicle now: a disc with a wedge along the camera's optical axis. The pose comes from the live
// keyframes or, when this page's server may not read them, from the map's latest keyframe.
function drawPoseMark(parent, x, y, forward, r) {
  const g = el("g", { class: "pose" }, parent);
  const [fx, fy] = [forward[0], -forward[1]];  // map (x, z) -> screen (x, -z)
  if (fx || fy) {
    const side = [-fy * r * 0.9, fx * r * 0.9], tip = [x + fx * r * 2.6, y + fy * r * 2.6];
    el("polygon", { points: `${tip[0]},${tip[1]} ${x + side[0]},${y + side[1]} ${x - side[0]},${y - side[1]}`,
                    class: "pose-heading" }, g);
  }
  el("circle", { cx: x, cy: y, r, class: "pose-body" }, g);
  return g;
}

function drawPose() {
  $("layer-pose").replaceChildren();
  const pose = state.pose;
  if (!pose || !Array.isArray(pose.position) || !state.positions.size) { $("pose-info").textContent = ""; return; }
  const [x, y] = toSvg(pose.position);
  const mark = drawPoseMark($("layer-pose"), x, y, pose.forward || [0, 0], state.unit * 3);
  mark.id = "pose-marker";
  mark.dataset.keyframe = pose.keyframe ?? "";
  mark.dataset.source = pose.source || "";
  el("title", {}, mark).textContent = `the vehicle at keyframe ${pose.keyframe}`;
  $("pose-info").textContent = `Vehicle at x ${pose.position[0].toFixed(1)} m, z ${pose.position[2].toFixed(1)} m` +
    ` (keyframe ${pose.keyframe}${pose.source === "map" ? ", the map's latest" : ", live"}).`;
}

function onPose(pose) {
  state.pose = pose;
  drawPose();
}

// The camera picture: fetched again only when the server has a newer frame (the server encodes at most
// twice a second and only on request, so a page never slows the stack).
function drawCamera(camera) {
  if (!camera || !camera.frames) {
    $("camera").hidden = true;
    $("camera-info").textContent = "no camera picture (no frame sent yet, or this bus user may not read the camera)";
    return;
  }
  if (camera.frames === state.cameraIndex) return;
  state.cameraIndex = camera.frames;
  const image = new Image();
  image.onload = () => {
    $("camera").src = image.src; $("camera").hidden = false;
    $("camera-info").textContent = `camera, ${image.naturalWidth}x${image.naturalHeight} (newest frame)`;
  };
  image.src = `/api/camera.jpg?n=${camera.frames}`;
}

function nearestNode(x, y) {
  let best = null, bestD = Infinity;
  for (const [id, p] of state.positions) {
    const [px, py] = toSvg(p), d = (px - x) ** 2 + (py - y) ** 2;
    if (d < bestD) { bestD = d; best = id; }
  }
  return best;
}

// Start: a black disc with "S"; goal: a black square with "G" (shape and letter, not colour, tell them apart).
function drawEnd(parent, x, y, r, kind) {
  const g = el("g", { class: `end ${kind}` }, parent);
  if (kind === "start") el("circle", { cx: x, cy: y, r }, g);
  else el("rect", { x: x - r * 0.9, y: y - r * 0.9, width: r * 1.8, height: r * 1.8 }, g);
  el("text", { x, y: y + r * 0.42, "font-size": r * 1.2, class: "end-label" }, g).textContent = kind === "start" ? "S" : "G";
  return g;
}

function drawEnds() {
  $("layer-ends").replaceChildren();
  state.picks.forEach((id, i) => {
    const p = state.positions.get(id); if (!p) return;
    const [x, y] = toSvg(p);
    drawEnd($("layer-ends"), x, y, state.unit * 4, i ? "goal" : "start");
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
    else if (message.type === "pose") onPose(message.pose);
    else if (message.type === "status") {
      drawStatus(message);
      if (message.pose && !state.pose) onPose(message.pose);
      drawCamera(message.camera);
    }
  };
}

// The plan controls from the planner's own contract (shared/plan.py via /api/parameters): its layers, and
// "thin" choices within its range. Until they arrive the page offers the places layer and the complete set.
const THIN_CHOICES = [8, 3];

function planControls(contract) {
  const layers = contract && Array.isArray(contract.layers) && contract.layers.length ? contract.layers : ["places"];
  const [lo, hi] = contract && Array.isArray(contract.thin) ? contract.thin : [1, 0];
  const keep = [$("plan-layer").value, $("plan-thin").value];
  $("plan-layer").replaceChildren(...layers.map((name) => new Option(name, name)));
  $("plan-thin").replaceChildren(new Option("all (complete set)", ""),
    ...THIN_CHOICES.filter((n) => n >= lo && n <= hi).map((n) => new Option(`at most ${n} different`, String(n))));
  if (keep[0] && layers.includes(keep[0])) $("plan-layer").value = keep[0];
  if (keep[1]) $("plan-thin").value = keep[1];
  $("plan-options").dataset.ready = contract ? "yes" : "no";
}

async function loadPlanControls() {
  planControls(null);
  try {
    planControls(await (await fetch("/api/parameters")).json());
  } catch (error) {
    $("plan-info").textContent = `the plan options could not be read (${error.message}); planning on places`;
  }
}

$("map").addEventListener("click", onMapClick);
for (const id of ["front-x", "front-y"]) $(id).addEventListener("change", () => state.plan && drawFront(state.plan));
window.addEventListener("resize", drawCompass);
loadPlanControls();
connect();

// A new layer or thinning asks the shown plan again.
for (const id of ["plan-layer", "plan-thin"]) {
  $(id).addEventListener("change", () => { if (state.plan) requestPlan(state.plan.start, state.plan.goal); });
}
