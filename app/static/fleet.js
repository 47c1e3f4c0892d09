// rfid-pose fleet page: every station on the broker and the boxes each holds (served by `rfid-pose
// fleet`). Data: the websocket /ws/poses (snapshot array, then one pose per change, each with
// `station`) and GET /stations (polled: online/offline, since) and /readyz (the broker link).
// A token, where the fleet has one, comes from `#token=` and stays in sessionStorage, as on a station.

const TOKEN_KEY = "rfid-pose-token";
const POLL_MS = 2000;
const $ = (sel) => document.querySelector(sel);
const state = { token: null, poses: new Map(), stations: [], ws: null, wsOpens: 0, errors: new Map() };

function setError(source, message) {
  if (message) state.errors.set(source, message); else state.errors.delete(source);
  $("#errors").replaceChildren(...[...state.errors].map(([s, m]) => {
    const p = document.createElement("p"); p.dataset.source = s; p.textContent = `${s}: ${m}`; return p;
  }));
}

function readToken() {
  const match = /(?:^|[#&])token=([^&]*)/.exec(location.hash);
  if (match) {
    sessionStorage.setItem(TOKEN_KEY, decodeURIComponent(match[1]));
    history.replaceState(null, "", location.pathname + location.search);
  }
  state.token = sessionStorage.getItem(TOKEN_KEY);
}

async function api(path) {
  const headers = state.token ? { Authorization: `Bearer ${state.token}` } : {};
  return fetch(path, { headers, cache: "no-store" });
}

const fmt = (v) => (v == null || !Number.isFinite(v) ? "—" : v.toFixed(1));

function cell(tr, text) { const td = document.createElement("td"); td.textContent = text; tr.append(td); }

function render() {
  const byStation = new Map(state.stations.map((s) => [s.station, []]));
  for (const pose of state.poses.values()) {
    const name = pose.station || "?";
    if (!byStation.has(name)) byStation.set(name, []);
    byStation.get(name).push(pose);
  }
  const info = new Map(state.stations.map((s) => [s.station, s]));
  const blocks = [...byStation.keys()].sort().map((name) => {
    const st = info.get(name) || { state: "unknown", since: null };
    const div = document.createElement("div");
    div.className = "station"; div.dataset.station = name; div.dataset.state = st.state;
    const h = document.createElement("h3");
    const badge = document.createElement("span");
    badge.className = `badge ${st.state === "online" ? "ok" : st.state === "offline" ? "down" : "unknown"}`;
    badge.textContent = st.state;
    h.append(`${name} `, badge, ` since ${st.since || "?"}`);
    const table = document.createElement("table");
    const head = document.createElement("tr");
    for (const t of ["EPC", "status", "present", "side up", "φ °", "P (x, y, z)", "frame time"]) {
      const th = document.createElement("th"); th.textContent = t; head.append(th);
    }
    table.append(head);
    for (const p of byStation.get(name).sort((a, b) => a.epc.localeCompare(b.epc))) {
      const tr = document.createElement("tr");
      tr.dataset.epc = p.epc;
      cell(tr, p.epc); cell(tr, p.status); cell(tr, p.present ? "yes" : "gone"); cell(tr, p.side ?? "—");
      cell(tr, fmt(p.phi_deg)); cell(tr, Array.isArray(p.P) ? p.P.map(fmt).join(", ") : "—");
      cell(tr, p.captured_at || "—");
      table.append(tr);
    }
    div.append(h, table);
    return div;
  });
  $("#stations").replaceChildren(...blocks);
  $("#no-stations").hidden = blocks.length > 0;
  const online = state.stations.filter((s) => s.state === "online").length;
  $("#station-count").textContent = `${online}/${state.stations.length} stations online`;
  $("#station-count").className = `badge ${online === state.stations.length && online ? "ok" : "unknown"}`;
}

function connect() {
  const url = new URL("/ws/poses", location.href);
  url.protocol = location.protocol === "https:" ? "wss:" : "ws:";
  if (state.token) url.searchParams.set("token", state.token);
  const ws = new WebSocket(url);
  state.ws = ws;
  ws.onopen = () => {
    state.wsOpens += 1; document.body.dataset.ws = "open"; document.body.dataset.wsOpens = String(state.wsOpens);
    $("#conn").textContent = "live"; $("#conn").className = "badge open"; setError("websocket", null);
  };
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (Array.isArray(msg)) { state.poses.clear(); for (const p of msg) state.poses.set(p.epc, p); }
    else if (msg && msg.epc) state.poses.set(msg.epc, msg);
    else if (msg && msg.title) setError("websocket", `${msg.title}: ${msg.detail || ""}`);
    render();
  };
  ws.onclose = (ev) => {
    document.body.dataset.ws = "closed"; $("#conn").textContent = "reconnecting…"; $("#conn").className = "badge closed";
    setError("websocket", `closed (${ev.code}); reconnecting in 2 s`);
    setTimeout(connect, 2000);
  };
}

async function poll() {
  try {
    const r = await api("/stations");
    if (!r.ok) { setError("stations", `${r.status} ${r.statusText}`); return; }
    state.stations = await r.json(); setError("stations", null);
    const ready = await api("/readyz");
    const body = await ready.json();
    const comp = body.components && body.components.broker;
    $("#status-broker").textContent = `broker ${comp ? comp.detail : "?"}`;
    $("#status-broker").className = `badge ${ready.status === 200 ? "ok" : "down"}`;
    render();
  } catch (err) {
    setError("stations", `cannot reach the fleet view: ${err.message}`);
  }
}

readToken();
connect();
poll();
setInterval(poll, POLL_MS);
window.rfidFleet = { state, render };
