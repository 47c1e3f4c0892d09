// rfid-pose dashboard: one ES module, no build step, nothing from elsewhere.
//
// Data: the websocket /ws/poses (a snapshot array on connect, then one pose object per change) is the
// source of the poses; REST fills in what changes without a pose: /dashboard/scene (field of view,
// antenna zones; once), /readyz (reader, camera, PML status; polled), /tags (polled) and /frame.jpg
// (the annotated camera frame; polled with If-None-Match). With RFID_POSE_API_TOKEN set, REST calls
// carry `Authorization: Bearer` and the websocket a `base64url.bearer.<token>` subprotocol (browsers
// cannot put headers on a websocket; a URL would be logged). The token comes from `#token=` in the URL or from the dialog, and stays in
// sessionStorage (this tab only). Every failure is shown in the error banner, never swallowed.

const TOKEN_KEY = "rfid-pose-token";
const STATUS_POLL_MS = 2000;
const POSES_POLL_MS = 5000;
const FRAME_POLL_MS = 1000;
const BACKOFF_MIN_MS = 500;
const BACKOFF_MAX_MS = 10000;
const ERROR_STATUSES = new Set(["no_pattern", "pml_error", "camera_error", "reader_error", "not_in_view"]);
const DEPARTED_VISIBLE_S = 30; // a departed box fades out of the top view over this long (the table keeps it)
const SVG_NS = "http://www.w3.org/2000/svg";

const $ = (sel) => document.querySelector(sel);

const state = {
  token: null,
  poses: new Map(), // EPC -> latest pose JSON
  lastGeometry: new Map(), // EPC -> last pose that had P and R: where an erroring box was last seen
  departedAt: new Map(), // EPC -> when this page learnt it departed (ms, browser clock)
  candidateNames: new Map(), // candidate key -> "?n", shown in the top view and the table
  scene: null,
  ws: null,
  wsOpens: 0,
  wsAttempt: 0,
  reconnectTimer: null,
  reconnectAt: 0,
  countdown: null,
  clockSkewMs: 0, // server clock - browser clock, from HTTP Date headers (ages use the server's clock)
  frameEtag: null,
  frameUrl: null,
  errors: new Map(), // source -> message
  authWanted: false,
};

// ---------------------------------------------------------------------------------------------- errors

function setError(source, message) {
  if (message) state.errors.set(source, message);
  else state.errors.delete(source);
  const box = $("#errors");
  box.replaceChildren(
    ...[...state.errors].map(([src, msg]) => {
      const p = document.createElement("p");
      p.dataset.source = src;
      p.textContent = `${src}: ${msg}`;
      return p;
    }),
  );
}

async function problemText(response) {
  // Problem bodies (RFC 9457) say what went wrong; anything else is reported by its status line.
  try {
    const body = await response.json();
    if (body && (body.detail || body.title)) return `${response.status} ${body.title || ""}: ${body.detail || ""}`.trim();
  } catch (_) { /* not JSON */ }
  return `${response.status} ${response.statusText}`;
}

// ----------------------------------------------------------------------------------------------- token

function readToken() {
  const match = /(?:^|[#&])token=([^&]*)/.exec(location.hash);
  if (match) {
    sessionStorage.setItem(TOKEN_KEY, decodeURIComponent(match[1]));
    // Out of the address bar (and of bookmarks, history and screenshots) once it is stored.
    history.replaceState(null, "", location.pathname + location.search);
  }
  state.token = sessionStorage.getItem(TOKEN_KEY);
}

function askToken(why) {
  const dialog = $("#token-dialog");
  if (dialog.open) return;
  state.authWanted = true;
  $("#token-why").textContent = why;
  $("#token-input").value = "";
  dialog.showModal();
}

function setupTokenDialog() {
  const dialog = $("#token-dialog");
  $("#token-form").addEventListener("submit", (ev) => {
    const value = $("#token-input").value.trim();
    if (!value) { ev.preventDefault(); return; }
    sessionStorage.setItem(TOKEN_KEY, value);
    state.token = value;
    state.authWanted = false;
    setError("auth", null);
    restartAll();
  });
  $("#token-cancel").addEventListener("click", () => dialog.close());
  $("#token-button").addEventListener("click", () => askToken("Set the API token of this service."));
}

// ------------------------------------------------------------------------------------------------ REST

async function api(path, options = {}) {
  const headers = new Headers(options.headers || {});
  if (state.token) headers.set("Authorization", `Bearer ${state.token}`);
  const response = await fetch(path, { ...options, headers, cache: "no-store" });
  const date = response.headers.get("Date");
  if (date) {
    const skew = Date.parse(date) - Date.now();
    // Date has 1 s resolution: only a clearly different server clock is worth correcting for.
    state.clockSkewMs = Math.abs(skew) > 2000 ? skew : 0;
  }
  if (response.status === 401) {
    setError("auth", "the service wants its API token (401)");
    askToken(state.token ? "The token was refused: enter the right one." : "This service needs its API token.");
    throw new AuthError(path);
  }
  return response;
}

class AuthError extends Error {}

// --------------------------------------------------------------------------------------------- geometry

function phiOf(pose) {
  if (pose.phi_deg != null) return pose.phi_deg;
  if (pose.theta_deg != null) return pose.theta_deg + (pose.delta_deg || 0);
  return null;
}

// The footprint of a box on the surface: its 8 corners P + R·(±H/2, ±W/2, ±L/2) seen from above, as a
// convex hull. Object axes (SPEC §2): x ∥ height, y ∥ width, z ∥ length; R's columns are those axes.
function footprint(pose) {
  const { P, R, dims } = pose;
  const half = [dims.height / 2, dims.width / 2, dims.length / 2];
  const pts = [];
  for (const sx of [-1, 1]) for (const sy of [-1, 1]) for (const sz of [-1, 1]) {
    const o = [sx * half[0], sy * half[1], sz * half[2]];
    pts.push([
      P[0] + R[0][0] * o[0] + R[0][1] * o[1] + R[0][2] * o[2],
      P[1] + R[1][0] * o[0] + R[1][1] * o[1] + R[1][2] * o[2],
    ]);
  }
  return convexHull(pts);
}

function convexHull(points) {
  const pts = points.slice().sort((a, b) => a[0] - b[0] || a[1] - b[1]);
  const cross = (o, a, b) => (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
  const lower = [];
  for (const p of pts) {
    while (lower.length >= 2 && cross(lower[lower.length - 2], lower[lower.length - 1], p) <= 1e-9) lower.pop();
    lower.push(p);
  }
  const upper = [];
  for (const p of pts.reverse()) {
    while (upper.length >= 2 && cross(upper[upper.length - 2], upper[upper.length - 1], p) <= 1e-9) upper.pop();
    upper.push(p);
  }
  return lower.slice(0, -1).concat(upper.slice(0, -1));
}

// Environment Y points up (Z up, seen from the camera side); SVG y points down: y_svg = -Y.
const sv = ([x, y]) => [x, -y];

function el(name, attrs = {}, text = null) {
  const node = document.createElementNS(SVG_NS, name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  if (text != null) node.textContent = text;
  return node;
}

const pointsAttr = (pts) => pts.map((p) => sv(p).map((v) => v.toFixed(2)).join(",")).join(" ");

// ----------------------------------------------------------------------------------------------- poses

function shortEpc(epc) {
  return epc && epc.length > 12 ? `${epc.slice(0, 4)}…${epc.slice(-6)}` : epc || "?";
}

// One of: present, pending, ambiguous, error, departed. Departure wins: a box that left keeps its last
// pose, and the operator first needs to know it is gone.
function stateOf(pose) {
  if (!pose.present) return "departed";
  if (pose.status === "ok") return "present";
  if (pose.status === "pending") return "pending";
  if (pose.status === "ambiguous") return "ambiguous";
  if (pose.status === "uncertain") return "uncertain";
  return ERROR_STATUSES.has(pose.status) ? "error" : "pending";
}

const hasGeometry = (p) => Array.isArray(p.P) && Array.isArray(p.R) && p.dims && p.side != null;

function acceptPose(pose) {
  if (!pose || typeof pose.epc !== "string") return;
  const before = state.poses.get(pose.epc);
  state.poses.set(pose.epc, pose);
  if (hasGeometry(pose)) state.lastGeometry.set(pose.epc, pose);
  if (pose.present) state.departedAt.delete(pose.epc);
  else if (!state.departedAt.has(pose.epc)) {
    // Seen leaving now, or already gone when the page came: then its last frame says roughly when.
    const seen = before && before.present ? Date.now()
      : (Date.parse(pose.captured_at || "") - state.clockSkewMs) || Date.now();
    state.departedAt.set(pose.epc, Math.min(seen, Date.now()));
  }
}

const departedAge = (epc) => (state.departedAt.has(epc) ? (Date.now() - state.departedAt.get(epc)) / 1000 : 0);

// How high the box's up face is, and what it rests on: support = P.z - h/2, where h is the box's extent
// along Z (R's third row times the dimensions: x ∥ height, y ∥ width, z ∥ length).
function heightOf(pose) {
  const { P, R, dims } = pose;
  const h = Math.abs(R[2][0]) * dims.height + Math.abs(R[2][1]) * dims.width + Math.abs(R[2][2]) * dims.length;
  const support = P[2] - h / 2;
  const stacked = (pose.quality && pose.quality.support === "stack") || support > Math.max(1, 0.02 * h);
  return { top: P[2] + h / 2, support, stacked };
}

// The candidates of every ambiguous box, one entry per distinct pattern (two boxes of one SKU share
// theirs), numbered ?1, ?2, ... in reading order of the top view.
function candidatesInView() {
  const byKey = new Map();
  for (const pose of state.poses.values()) {
    if (!pose.present || pose.status !== "ambiguous" || !Array.isArray(pose.candidates) || !pose.dims) continue;
    for (const c of pose.candidates) {
      const key = `${c.P[0].toFixed(0)},${c.P[1].toFixed(0)},${c.side}`;
      const entry = byKey.get(key) || { key, cand: c, dims: pose.dims, epcs: [] };
      entry.epcs.push(pose.epc);
      byKey.set(key, entry);
    }
  }
  const list = [...byKey.values()].sort((a, b) => b.cand.P[1] - a.cand.P[1] || a.cand.P[0] - b.cand.P[0]);
  state.candidateNames = new Map(list.map((e, i) => [e.key, `?${i + 1}`]));
  return list.map((e) => ({ ...e, name: state.candidateNames.get(e.key) }));
}

function candidateNamesOf(pose) {
  if (!Array.isArray(pose.candidates)) return [];
  return pose.candidates.map((c) => state.candidateNames.get(`${c.P[0].toFixed(0)},${c.P[1].toFixed(0)},${c.side}`) || "?");
}

function ageText(pose) {
  if (!pose.captured_at) return "—";
  const s = (Date.now() + state.clockSkewMs - Date.parse(pose.captured_at)) / 1000;
  if (!Number.isFinite(s)) return "—";
  if (s < 0.5) return "now";
  if (s < 90) return `${s.toFixed(0)} s`;
  if (s < 5400) return `${(s / 60).toFixed(0)} min`;
  return `${(s / 3600).toFixed(1)} h`;
}

const fmt = (v, digits = 1) => (v == null || !Number.isFinite(v) ? "—" : v.toFixed(digits));

function sortedPoses() {
  return [...state.poses.values()].sort((a, b) => {
    if (a.present !== b.present) return a.present ? -1 : 1;
    return (Date.parse(b.captured_at || 0) || 0) - (Date.parse(a.captured_at || 0) || 0) || a.epc.localeCompare(b.epc);
  });
}

function renderTable() {
  const tbody = $("#poses tbody");
  const rows = sortedPoses().map((pose) => {
    const tr = document.createElement("tr");
    const st = stateOf(pose);
    tr.className = st;
    tr.dataset.epc = pose.epc;
    tr.dataset.status = pose.status;
    tr.dataset.present = String(pose.present);
    const cells = [];
    const epc = document.createElement("td");
    const code = document.createElement("code");
    code.textContent = shortEpc(pose.epc);
    code.title = pose.epc;
    epc.append(code);
    if (pose.urn) {
      const urn = document.createElement("span");
      urn.className = "urn";
      urn.textContent = pose.urn;
      epc.append(urn);
    }
    cells.push(epc);
    const status = document.createElement("td");
    const badge = document.createElement("span");
    badge.className = `st ${st}`;
    badge.textContent = pose.present ? pose.status : `departed (${pose.status})`;
    status.append(badge);
    if (pose.detail) {
      const d = document.createElement("span");
      d.className = "detail";
      d.textContent = pose.detail;
      status.append(d);
    }
    if (pose.present && pose.status === "ambiguous" && Array.isArray(pose.candidates)) {
      const c = document.createElement("span");
      c.className = "candidates";
      c.textContent = `may be ${candidateNamesOf(pose).join(", ")} (dashed in the top view)`;
      status.append(c);
    }
    cells.push(status);
    const text = (t, cls) => {
      const td = document.createElement("td");
      td.textContent = t;
      if (cls) td.className = cls;
      return td;
    };
    cells.push(text(pose.side ?? "—", "side"));
    const phi = phiOf(pose);
    cells.push(text(phi == null ? "—" : fmt(((phi % 360) + 360) % 360), "phi"));
    const pos = text(pose.P ? `${pose.P.map((v) => fmt(v)).join(", ")} ${pose.units}` : "—", "pos");
    if (pose.uncertainty) pos.title = `95 %: within ${fmt(pose.uncertainty.xy_95, 3)} ${pose.units} on the shelf, ${fmt(pose.uncertainty.angle_95_deg, 2)}° in yaw`;
    cells.push(pos);
    cells.push(text(pose.antenna ?? "—", "antenna"));
    cells.push(text(ageText(pose), "age"));
    cells.push(text(pose.frame ?? "—", "frame"));
    cells.push(text(pose.method ?? "—", "method"));
    tr.append(...cells);
    return tr;
  });
  tbody.replaceChildren(...rows);
  $("#no-poses").hidden = rows.length > 0;
  const present = [...state.poses.values()].filter((p) => p.present).length;
  $("#pose-count").textContent = `${present} present, ${state.poses.size} known`;
}

function refreshAges() {
  for (const tr of document.querySelectorAll("#poses tbody tr")) {
    const pose = state.poses.get(tr.dataset.epc);
    if (pose) tr.querySelector("td.age").textContent = ageText(pose);
  }
}

// -------------------------------------------------------------------------------------------- top view

function extentOf() {
  const xs = [], ys = [];
  const add = (pts) => { for (const [x, y] of pts) { xs.push(x); ys.push(y); } };
  if (state.scene) {
    add(state.scene.fov);
    for (const z of state.scene.antenna_zones) add(z.polygon);
  }
  for (const pose of state.lastGeometry.values()) add(footprint(pose));
  if (!xs.length) return { x0: 0, y0: 0, x1: 400, y1: 300 };
  return { x0: Math.min(...xs), y0: Math.min(...ys), x1: Math.max(...xs), y1: Math.max(...ys) };
}

function niceStep(span) {
  const raw = span / 8;
  const p = 10 ** Math.floor(Math.log10(raw));
  return [1, 2, 5, 10].map((m) => m * p).find((s) => s >= raw);
}

let extentKey = "";

function renderStatic() {
  const svg = $("#topview");
  const e = extentOf();
  const pad = Math.max(e.x1 - e.x0, e.y1 - e.y0) * 0.06;
  const x0 = e.x0 - pad, x1 = e.x1 + pad, y0 = e.y0 - pad, y1 = e.y1 + pad;
  const key = [x0, x1, y0, y1].map((v) => v.toFixed(1)).join("/") + (state.scene ? "s" : "");
  if (key === extentKey) return; // grid, zones and field of view only change with the extent
  extentKey = key;
  svg.setAttribute("viewBox", `${x0} ${-y1} ${x1 - x0} ${y1 - y0}`);
  svg.dataset.units = state.scene ? state.scene.units : "";
  // Text is drawn at a size that reads the same whatever the units: one "px" of the view box.
  const unitPx = (x1 - x0) / (svg.clientWidth || 600);
  svg.style.setProperty("--u", unitPx);
  svg.dataset.unitPx = String(unitPx);

  const grid = $("#layer-grid");
  const step = niceStep(Math.max(x1 - x0, y1 - y0));
  const g = el("g", { class: "grid" });
  for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) g.append(el("line", { x1: x, x2: x, y1: -y0, y2: -y1 }));
  for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) g.append(el("line", { x1: x0, x2: x1, y1: -y, y2: -y }));
  const axis = el("g", { class: "axis" });
  axis.append(el("line", { x1: 0, y1: 0, x2: step, y2: 0 }), el("line", { x1: 0, y1: 0, x2: 0, y2: -step }));
  const fs = 11 * unitPx;
  axis.append(el("text", { x: step - fs, y: -4 * unitPx, "font-size": fs }, "X"));
  axis.append(el("text", { x: 4 * unitPx, y: -step + fs, "font-size": fs }, "Y"));
  axis.append(el("text", { x: x0 + 4 * unitPx, y: -y0 - 4 * unitPx, "font-size": fs }, `grid ${step} ${state.scene ? state.scene.units : ""}`));
  grid.replaceChildren(g, axis);

  const zones = $("#layer-zones");
  const fov = $("#layer-fov");
  zones.replaceChildren();
  fov.replaceChildren();
  if (!state.scene) return;
  state.scene.antenna_zones.forEach((z, i) => {
    const zg = el("g", { class: "zone", "data-antenna": z.antenna });
    zg.append(el("polygon", { points: pointsAttr(z.polygon) }));
    // Top-left inside the zone, one line per antenna, under the camera view's label.
    const [lx, ly] = sv([Math.min(...z.polygon.map((p) => p[0])), Math.max(...z.polygon.map((p) => p[1]))]);
    zg.append(el("text", { x: lx + 4 * unitPx, y: ly + (28 + 13 * i) * unitPx, "font-size": fs },
      `antenna ${z.antenna} zone (${z.source})`));
    zones.append(zg);
  });
  const fg = el("g", { class: "fov" });
  fg.append(el("polygon", { points: pointsAttr(state.scene.fov) }));
  const top = state.scene.fov.reduce((a, b) => (b[1] > a[1] ? b : a), state.scene.fov[0]);
  if (top) {
    const [tx, ty] = sv([Math.min(...state.scene.fov.map((p) => p[0])), top[1]]);
    fg.append(el("text", { x: tx + 4 * unitPx, y: ty + 13 * unitPx, "font-size": fs }, "camera view"));
  }
  fov.append(fg);
}

// Label placement: each label tries spots around its box, nearest first, and takes the first that
// overlaps no label placed before it (present boxes first); with none free it drops its detail lines,
// then, still crowded, it is left out of the view (the box's tooltip and the table still say it all).
const LABEL_SPOTS = [[1, -1], [1, 1], [-1, -1], [-1, 1], [0, -1.6], [0, 1.6], [2.2, -1], [-2.2, -1], [2.2, 1], [-2.2, 1], [0, -3], [0, 3]];

function placeLabel(placed, cx, cy, lines, fs, unitPx, bounds) {
  const lh = fs * 1.2;
  for (const keep of [lines.length, 1]) {
    const shown = lines.slice(0, keep);
    const w = Math.max(...shown.map((l) => l.text.length)) * fs * 0.58;
    const h = shown.length * lh;
    for (const [dx, dy] of LABEL_SPOTS) {
      const gap = 8 * unitPx;
      const x = dx > 0 ? cx + gap * dx : dx < 0 ? cx + gap * dx - w : cx - w / 2;
      const y = dy < 0 ? cy + gap * dy - h : cy + gap * dy;
      const r = { x, y, w, h };
      if (x < bounds.x0 || y < bounds.y0 || x + w > bounds.x1 || y + h > bounds.y1) continue;
      if (placed.some((o) => r.x < o.x + o.w && o.x < r.x + r.w && r.y < o.y + o.h && o.y < r.y + r.h)) continue;
      placed.push(r);
      return { ...r, lines: shown, far: Math.abs(dx) > 1 || Math.abs(dy) > 1 };
    }
  }
  return null;
}

function renderBoxes() {
  const layer = $("#layer-boxes");
  const labels = $("#layer-labels");
  const svg = $("#topview");
  const unitPx = Number(svg.dataset.unitPx || 1);
  const fs = 11 * unitPx;
  const showDeparted = $("#show-departed") && $("#show-departed").checked;
  const vb = (svg.getAttribute("viewBox") || "0 0 1 1").split(/\s+/).map(Number);
  const bounds = { x0: vb[0], y0: vb[1], x1: vb[0] + vb[2], y1: vb[1] + vb[3] };
  const groups = [];
  const items = [];
  for (const pose of sortedPoses()) {
    const geom = hasGeometry(pose) ? pose : state.lastGeometry.get(pose.epc);
    if (!geom) continue; // never posed: only the table can show it
    const st = stateOf(pose);
    let opacity = 1;
    if (st === "departed") {
      const age = departedAge(pose.epc);
      if (!showDeparted && age > DEPARTED_VISIBLE_S) continue;
      opacity = showDeparted ? Math.max(0.35, 1 - age / DEPARTED_VISIBLE_S) : Math.max(0.15, 1 - age / DEPARTED_VISIBLE_S);
    }
    items.push({ pose, geom, st, opacity, height: heightOf(geom) });
  }
  // Departed first and lower boxes first, so that present and stacked boxes are drawn on top.
  const drawOrder = items.slice()
    .sort((a, b) => ((b.st === "departed") - (a.st === "departed")) || (a.height.top - b.height.top));
  for (const { pose, geom, st, opacity, height } of drawOrder) {
    const stale = geom !== pose;
    const g = el("g", {
      class: `box ${st}${stale ? " stale" : ""}${height.stacked ? " stacked" : ""}`,
      "data-epc": pose.epc,
      "data-status": pose.status,
      "data-px": geom.P[0],
      "data-py": geom.P[1],
      "data-pz": geom.P[2],
      "data-frame": geom.frame ?? "",
      opacity: opacity.toFixed(2),
    });
    const hull = footprint(geom);
    g.append(el("polygon", { points: pointsAttr(hull), class: "footprint" }));
    const phi = phiOf(geom);
    const [cx, cy] = sv(geom.P);
    g.append(el("circle", { cx, cy, r: 3 * unitPx, class: "centre" }));
    const unc = geom.uncertainty;
    if (unc) {
      // The 95 % bound of the centre, at true scale (often under a millimetre: then a hairline ring).
      g.append(el("circle", { cx, cy, r: unc.xy_95, class: "xy95", "data-xy95": unc.xy_95 }));
    }
    if (phi != null) {
      // The read direction, from the centre half-way to the footprint's edge and beyond a little.
      const reach = Math.max(...hull.map(([x, y]) => Math.hypot(x - geom.P[0], y - geom.P[1]))) * 0.8;
      const r = (phi * Math.PI) / 180;
      if (unc) {
        // The yaw's 95 % bound as a wedge about the read direction, out to the arrow's tip.
        const a = (Math.min(unc.angle_95_deg, 180) * Math.PI) / 180;
        const [p0, p1] = [r - a, r + a].map((t) => sv([geom.P[0] + Math.cos(t) * reach, geom.P[1] + Math.sin(t) * reach]));
        const large = a > Math.PI / 2 ? 1 : 0;
        // From r - a to r + a is counter-clockwise on screen too (Y drawn up): SVG's sweep flag 0.
        const d = `M ${cx} ${cy} L ${p0[0]} ${p0[1]} A ${reach} ${reach} 0 ${large} 0 ${p1[0]} ${p1[1]} Z`;
        g.append(el("path", { d, class: "angle95", "data-angle95": unc.angle_95_deg }));
      }
      const tip = sv([geom.P[0] + Math.cos(r) * reach, geom.P[1] + Math.sin(r) * reach]);
      g.append(el("line", { x1: cx, y1: cy, x2: tip[0], y2: tip[1], class: "read" }));
      const back = 7 * unitPx;
      for (const side of [-1, 1]) {
        const a = Math.atan2(cy - tip[1], cx - tip[0]) + side * 0.45;
        g.append(el("line", { x1: tip[0], y1: tip[1], x2: tip[0] + Math.cos(a) * back, y2: tip[1] + Math.sin(a) * back, class: "head" }));
      }
    }
    const title = el("title", {}, `${pose.epc}${pose.urn ? `\n${pose.urn}` : ""}\n${pose.status}${pose.detail ? `: ${pose.detail}` : ""}` +
      (height.stacked ? `\non a stack: rests at Z ${fmt(height.support)}, top at Z ${fmt(height.top)} ${geom.units}` : ""));
    g.append(title);
    groups.push(g);
  }
  layer.replaceChildren(...groups);

  // Labels, present boxes first (they matter most), each placed clear of the ones before it.
  const placed = [];
  const labelGroups = [];
  const labelOrder = items.slice().sort((a, b) => (a.st === "departed") - (b.st === "departed"));
  for (const { pose, geom, st, opacity, height } of labelOrder) {
    const [cx, cy] = sv(geom.P);
    const phi = phiOf(geom);
    const lines = [{ text: shortEpc(pose.epc), cls: "epc", size: 1 }];
    if (pose.urn) lines.push({ text: pose.urn, cls: "sub urn", size: 0.9 });
    const what = st === "present"
      ? `side ${geom.side} up · ${fmt(((phi % 360) + 360) % 360)}°`
      : `${pose.present ? pose.status : "departed"} · last: side ${geom.side} · ${fmt(((phi % 360) + 360) % 360)}°`;
    lines.push({ text: what, cls: "sub what", size: 0.9 });
    if (height.stacked) lines.push({ text: `on a stack · top Z ${fmt(height.top)} ${geom.units}`, cls: "sub stack", size: 0.9 });
    const spot = placeLabel(placed, cx, cy, lines, fs, unitPx, bounds);
    const lg = el("g", { class: `label ${st}`, "data-epc": pose.epc, opacity: opacity.toFixed(2) });
    if (!spot) {
      lg.dataset.hidden = "true";
      labelGroups.push(lg);
      continue;
    }
    lg.dataset.x = spot.x; lg.dataset.y = spot.y; lg.dataset.w = spot.w; lg.dataset.h = spot.h;
    if (spot.far) {
      const ex = Math.min(Math.max(cx, spot.x), spot.x + spot.w);
      const ey = Math.min(Math.max(cy, spot.y), spot.y + spot.h);
      lg.append(el("line", { x1: cx, y1: cy, x2: ex, y2: ey, class: "leader" }));
    }
    spot.lines.forEach((l, i) => {
      lg.append(el("text", { x: spot.x, y: spot.y + (i + 1) * fs * 1.2 - fs * 0.25, "font-size": fs * l.size, class: l.cls }, l.text));
    });
    labelGroups.push(lg);
  }
  labels.replaceChildren(...labelGroups);

  // Ambiguous boxes: every pattern that may be theirs, dashed and numbered (the table says whose).
  const cands = $("#layer-candidates");
  cands.replaceChildren(...candidatesInView().map((c) => {
    const g = el("g", { class: "candidate", "data-name": c.name, "data-epcs": c.epcs.join(","), "data-px": c.cand.P[0], "data-py": c.cand.P[1] });
    g.append(el("polygon", { points: pointsAttr(footprint({ P: c.cand.P, R: c.cand.R, dims: c.dims })) }));
    const [x, y] = sv(c.cand.P);
    g.append(el("circle", { cx: x, cy: y, r: 9 * unitPx }));
    g.append(el("text", { x, y, "font-size": fs }, c.name));
    g.append(el("title", {}, `${c.name}: may be ${c.epcs.join(" or ")} (side ${c.cand.side} up, φ ${fmt(c.cand.phi_deg)}°)`));
    return g;
  }));
}

let renderQueued = false;
function render() {
  if (renderQueued) return;
  renderQueued = true;
  requestAnimationFrame(() => {
    renderQueued = false;
    renderStatic();
    renderBoxes();
    renderTable();
  });
}

// ------------------------------------------------------------------------------------------- websocket

function setConn(kind, text) {
  const badge = $("#conn");
  badge.className = `badge ${kind}`;
  badge.textContent = text;
  document.body.dataset.ws = kind;
}

function wsUrl() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  return `${proto}//${location.host}/ws/poses`;
}

// The token goes in Sec-WebSocket-Protocol, never in the URL (which servers and proxies log):
// "base64url.bearer.<token>" next to "rfid-pose", which the service picks, so it is not echoed.
function wsProtocols() {
  if (!state.token) return ["rfid-pose"];
  const bytes = new TextEncoder().encode(state.token);
  let bin = "";
  bytes.forEach((b) => { bin += String.fromCharCode(b); });
  const b64url = btoa(bin).replace(/\+/g, "-").replace(/\//g, "_").replace(/=+$/, "");
  return ["rfid-pose", `base64url.bearer.${b64url}`];
}

function connect() {
  clearTimeout(state.reconnectTimer);
  clearInterval(state.countdown);
  state.reconnectTimer = null;
  setConn("connecting", state.wsAttempt ? `reconnecting (attempt ${state.wsAttempt + 1})…` : "connecting…");
  let opened = false;
  const ws = new WebSocket(wsUrl(), wsProtocols());
  state.ws = ws;
  ws.onopen = () => {
    opened = true;
    state.wsAttempt = 0;
    state.wsOpens += 1;
    document.body.dataset.wsOpens = String(state.wsOpens);
    setConn("open", "live");
    setError("websocket", null);
  };
  ws.onmessage = (ev) => {
    let msg;
    try {
      msg = JSON.parse(ev.data);
    } catch (err) {
      setError("websocket", `a message that is not JSON: ${err.message}`);
      return;
    }
    if (Array.isArray(msg)) {
      // A snapshot: the server's whole current view (after connect or subscribe).
      state.poses.clear();
      msg.forEach(acceptPose);
    } else if (msg && typeof msg.epc === "string") {
      acceptPose(msg);
    } else if (msg && msg.status && msg.title) {
      setError("websocket", `${msg.title}: ${msg.detail || ""}`);
      return;
    }
    render();
  };
  ws.onclose = async (ev) => {
    if (state.ws !== ws) return; // replaced on purpose (new token)
    state.ws = null;
    if (!opened) {
      // A refused handshake looks like 1006 to a page; ask REST whether the token is the reason.
      try {
        await api("/poses");
      } catch (err) {
        if (err instanceof AuthError) { setConn("closed", "needs token"); return; }
      }
    }
    const why = ev.code === 1013 ? "the service says this page fell behind (1013)"
      : ev.code === 1001 ? "the service is restarting (1001)"
      : ev.code === 1008 ? "token refused (1008)"
      : `connection lost (${ev.code}${ev.reason ? `: ${ev.reason}` : ""})`;
    scheduleReconnect(why);
  };
  ws.onerror = () => { /* onclose follows and says what to do */ };
}

function scheduleReconnect(why) {
  const base = Math.min(BACKOFF_MAX_MS, BACKOFF_MIN_MS * 2 ** state.wsAttempt);
  const delay = Math.round(base * (0.75 + Math.random() * 0.5)); // jitter: many pages do not reconnect in step
  state.wsAttempt += 1;
  state.reconnectAt = Date.now() + delay;
  setError("websocket", `${why}; reconnecting`);
  const tick = () => {
    if (!state.reconnectTimer) return;
    const left = Math.max(0, state.reconnectAt - Date.now());
    setConn("closed", `reconnecting in ${(left / 1000).toFixed(0)} s`);
  };
  state.reconnectTimer = setTimeout(connect, delay);
  clearInterval(state.countdown);
  state.countdown = setInterval(tick, 500);
  tick();
}

// ---------------------------------------------------------------------------------------------- status

function componentBadge(id, name, comp) {
  const badge = $(id);
  if (!comp) { badge.className = "badge unknown"; badge.textContent = `${name} ?`; return; }
  badge.className = `badge ${comp.ok ? "ok" : "down"}`;
  badge.textContent = `${name} ${comp.ok ? "ok" : "down"}`;
  badge.title = `${name}: ${comp.detail}`;
}

function renderStatus(ready) {
  const comps = (ready && ready.components) || {};
  componentBadge("#status-reader", "reader", comps.reader);
  componentBadge("#status-camera", "camera", comps.camera);
  componentBadge("#status-pml", "PML", comps.pml);
  const dl = $("#status-details");
  const rows = [];
  const add = (k, v) => {
    const dt = document.createElement("dt");
    dt.textContent = k;
    const dd = document.createElement("dd");
    dd.textContent = v;
    rows.push(dt, dd);
  };
  const errs = (e) => (e && Object.keys(e).length ? Object.entries(e).map(([k, v]) => `${k} ${v}`).join(", ") : "none");
  const r = comps.reader;
  if (r) {
    const i = r.info || {};
    add("reader", `${r.ok ? "ok" : "DOWN"}: ${r.detail} (for ${fmt(r.since_s, 0)} s)`);
    add("reader link", `${i.protocol || (state.scene && state.scene.reader_protocol) || "?"} at ${i.url || (state.scene && state.scene.reader_url) || "?"}`);
    add("rounds", `${i.rounds ?? "?"}, reconnects ${i.reconnects ?? "?"}, errors: ${errs(i.errors)}`);
    if (i.last_error) add("last reader error", i.last_error);
  }
  const c = comps.camera;
  if (c) {
    const i = c.info || {};
    add("camera", `${c.ok ? "ok" : "DOWN"}: ${c.detail} (for ${fmt(c.since_s, 0)} s)`);
    add("camera source", `${i.source ?? "?"}: ${i.frames ?? "?"} frames, ${i.dropped ?? 0} dropped, ${i.reconnects ?? 0} re-opens, errors: ${errs(i.errors)}`);
    if (i.last_error) add("last camera error", i.last_error);
  }
  const p = comps.pml;
  if (p) add("PML store", `${p.ok ? "ok" : "DOWN"}: ${p.detail}`);
  if (state.scene) add("calibration", `${state.scene.calibration_model}, ${state.scene.image_size.join("×")} px, ${state.scene.units}`);
  dl.replaceChildren(...rows);
}

function renderTags(tags) {
  const ul = $("#tags");
  if (!tags.length) {
    const li = document.createElement("li");
    li.textContent = "none";
    ul.replaceChildren(li);
    return;
  }
  ul.replaceChildren(...tags.map((t) => {
    const li = document.createElement("li");
    li.dataset.epc = t.epc;
    li.textContent = `${shortEpc(t.epc)} antenna ${t.antenna}, ${t.rssi_dbm == null ? "?" : t.rssi_dbm} dBm, ${t.present ? "present" : "not yet present"}, read ${fmt(t.last_seen_s)} s ago`;
    li.title = t.epc + (t.urn ? `\n${t.urn}` : "");
    return li;
  }));
}

async function pollStatus() {
  try {
    const r = await api("/readyz");
    if (r.status === 200 || r.status === 503) {
      renderStatus(await r.json()); // 503 is "not ready", and its body still says which part is down
      setError("status", null);
    } else {
      setError("status", await problemText(r));
    }
    const t = await api("/tags");
    if (t.ok) renderTags(await t.json());
    else setError("tags", await problemText(t));
    if (t.ok) setError("tags", null);
  } catch (err) {
    if (!(err instanceof AuthError)) setError("status", `cannot reach the service: ${err.message}`);
    renderStatus(null);
  }
}

async function loadScene() {
  try {
    const r = await api("/dashboard/scene");
    if (!r.ok) { setError("scene", await problemText(r)); return false; }
    state.scene = await r.json();
    $("#view-units").textContent = `(${state.scene.units}, Z up, seen from the camera)`;
    setError("scene", null);
    extentKey = "";
    render();
    return true;
  } catch (err) {
    if (!(err instanceof AuthError)) setError("scene", `cannot load the scene: ${err.message}`);
    return false;
  }
}

// The websocket sends a pose when it changes, not each time a box that stays put is posed again, so
// the frame and time of a still box's pose go stale on the page while the service keeps re-posing it.
// GET /poses now and then brings those in (only where it has a newer frame: the websocket may have
// delivered something newer meanwhile), so the table's ages say how old the pose really is.
async function pollPoses() {
  if (!state.ws || state.ws.readyState !== WebSocket.OPEN) return; // the snapshot on reconnect does it
  try {
    const r = await api("/poses");
    if (!r.ok) { setError("poses", await problemText(r)); return; }
    let changed = false;
    for (const pose of await r.json()) {
      const have = state.poses.get(pose.epc);
      const newer = have && pose.captured_at && (!have.captured_at || Date.parse(pose.captured_at) > Date.parse(have.captured_at));
      if (!have || newer) { acceptPose(pose); changed = true; }
    }
    setError("poses", null);
    if (changed) render();
  } catch (err) {
    if (!(err instanceof AuthError)) setError("poses", `cannot reach the service: ${err.message}`);
  }
}

// ----------------------------------------------------------------------------------------------- frame

async function pollFrame() {
  if (document.hidden) return; // a background tab need not pull JPEGs
  const caption = $("#frame-caption");
  try {
    const headers = state.frameEtag ? { "If-None-Match": state.frameEtag } : {};
    const r = await api("/frame.jpg", { headers });
    if (r.status === 304) return;
    if (!r.ok) {
      caption.textContent = `no frame: ${await problemText(r)}`;
      caption.className = "caption error";
      return;
    }
    const blob = await r.blob();
    const url = URL.createObjectURL(blob);
    const img = $("#frame");
    img.onload = () => { if (state.frameUrl && state.frameUrl !== url) URL.revokeObjectURL(state.frameUrl); state.frameUrl = url; };
    img.src = url;
    state.frameEtag = r.headers.get("ETag");
    const idx = r.headers.get("X-Frame-Index");
    const origin = r.headers.get("X-Frame-Origin");
    const dets = r.headers.get("X-Frame-Detections");
    const err = r.headers.get("X-Frame-Error");
    img.dataset.frame = idx || "";
    img.dataset.detections = dets || "0";
    caption.textContent = `frame ${idx} · ${origin === "pose" ? `posed, ${dets} pattern(s)` : "live view (no pose on it)"} · taken ${r.headers.get("X-Frame-Captured-At") || "?"}${err ? ` · camera: ${err}` : ""}`;
    caption.className = err ? "caption error" : "caption";
  } catch (err) {
    if (!(err instanceof AuthError)) {
      caption.textContent = `no frame: ${err.message}`;
      caption.className = "caption error";
    }
  }
}

// ------------------------------------------------------------------------------------------------ main

let timers = [];

function restartAll() {
  timers.forEach(clearInterval);
  timers = [];
  if (state.ws) {
    const old = state.ws;
    state.ws = null;
    old.close(1000, "new token");
  }
  state.wsAttempt = 0;
  start();
}

async function start() {
  connect();
  loadScene().then((ok) => {
    if (!ok) {
      // The service may still be starting (503): try again until it answers.
      const retry = setInterval(async () => { if (await loadScene()) clearInterval(retry); }, STATUS_POLL_MS);
      timers.push(retry);
    }
  });
  pollStatus();
  pollFrame();
  timers.push(setInterval(pollStatus, STATUS_POLL_MS));
  timers.push(setInterval(pollPoses, POSES_POLL_MS));
  timers.push(setInterval(pollFrame, FRAME_POLL_MS));
  timers.push(setInterval(refreshAges, 1000));
  // Departed boxes fade with time, not with messages: redraw while any of them is still fading.
  timers.push(setInterval(() => {
    if ([...state.departedAt.keys()].some((e) => departedAge(e) < DEPARTED_VISIBLE_S + 3)) render();
  }, 2000));
}

window.addEventListener("error", (ev) => setError("page", ev.message));
window.addEventListener("unhandledrejection", (ev) => setError("page", String(ev.reason && ev.reason.message || ev.reason)));
window.addEventListener("resize", () => { extentKey = ""; render(); });
$("#show-departed").addEventListener("change", () => render());

readToken();
setupTokenDialog();
start();

// For people and tests poking at the page from the console.
window.rfidPose = { state, render, accept: acceptPose, reconnect: () => { if (state.ws) state.ws.close(); else connect(); } };
