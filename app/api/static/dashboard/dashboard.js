// The live map: the REST lists seed the fleet, the WebSocket keeps it current (docs/api.md),
// a canvas draws it. The model and the geometry are in map.js.
//
// The API key comes from the URL fragment (`/dashboard/#token=...`, never sent to the server
// nor logged) or a prompt, and is kept for the browser tab only (sessionStorage). The fragment
// may also name a badge to select: `#token=...&badge=<DevEUI>` or `#badge=<DevEUI>`.

import { Fleet, age, fitView, isAlarm, polygonRings, project, scaleBar, toMetres, toPixel, zoomAt } from "./map.js";

const API = "/api/v1";
const TRACK_MINUTES = 30;
const fleet = new Fleet();
const canvas = document.getElementById("map");
const ctx = canvas.getContext("2d");
let token = takeToken();
let ref = null; // projection reference {lat, lon}: the facility origin, else the first data seen
let view = null; // {cx, cy, pxPerM}; null until fitted
let selected = null; // DevEUI
let track = []; // [{x, y}] of the selected badge
let socket = null;

// --- API ------------------------------------------------------------------------------------

function takeToken() {
  const fragment = new URLSearchParams(location.hash.slice(1));
  if (fragment.get("token")) {
    sessionStorage.setItem("badgetrack-token", fragment.get("token"));
    fragment.delete("token");
    const rest = fragment.toString();
    history.replaceState(null, "", location.pathname + location.search + (rest ? `#${rest}` : ""));
  }
  return sessionStorage.getItem("badgetrack-token");
}

/** `#badge=<DevEUI>`: the badge to select once loaded (a link from an alert, say). */
function linkedBadge() {
  return new URLSearchParams(location.hash.slice(1)).get("badge");
}

class ApiError extends Error {
  constructor(status, detail) { super(detail); this.status = status; }
}

async function api(path, options = {}) {
  const response = await fetch(API + path, {
    ...options, headers: { Authorization: `Bearer ${token}`, "Content-Type": "application/json" },
  });
  const body = await response.json().catch(() => ({}));
  if (!response.ok) throw new ApiError(response.status, body.detail || response.statusText);
  return body;
}

async function allBadges() {
  const items = [];
  for (let offset = 0; ; offset += 1000) {
    const page = await api(`/badges?limit=1000&offset=${offset}`);
    items.push(...page);
    if (page.length < 1000) return items;
  }
}

async function load() {
  try {
    const [facilities, geofences, badges, alerts] = await Promise.all([
      api("/facilities"), api("/geofences"), allBadges(), api("/alerts?limit=200"),
    ]);
    const facility = facilities.find((f) => f.origin) || facilities[0];
    if (facility) document.getElementById("facility").textContent = facility.name;
    // One facility in view (admin and manager keys): its evacuation. An operator sees several,
    // and the API names one explicitly; the page does not guess which.
    if (facilities.length === 1) offerEvacuation(facilities[0]);
    if (facility && facility.origin) ref = { lat: facility.origin.lat, lon: facility.origin.lon };
    fleet.setGeofences(geofences);
    fleet.setBadges(badges);
    fleet.setAlerts(alerts.items);
    ensureRef();
    fit();
    renderLists();
    connect();
    const linked = linkedBadge();
    if (linked) select(linked.toLowerCase());
  } catch (error) {
    if (error instanceof ApiError && (error.status === 401 || error.status === 403)) login(error.message);
    else throw error;
  }
}

function login(message) {
  const dialog = document.getElementById("login");
  const problem = document.getElementById("login-error");
  problem.hidden = !message;
  problem.textContent = message ? `Refused: ${message}` : "";
  dialog.onclose = () => {
    token = document.getElementById("token").value.trim();
    sessionStorage.setItem("badgetrack-token", token);
    load();
  };
  dialog.showModal();
}

// --- live stream ----------------------------------------------------------------------------

function connect(delayMs = 500) {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const status = document.getElementById("connection");
  status.className = "status connecting";
  status.textContent = "connecting";
  socket = new WebSocket(`${scheme}://${location.host}${API}/live?token=${encodeURIComponent(token)}`);
  socket.onopen = () => {
    status.className = "status open";
    status.textContent = "live";
    delayMs = 500;
  };
  socket.onmessage = (event) => {
    const changed = fleet.apply(JSON.parse(event.data), new Date().toISOString());
    if (changed) {
      ensureRef();
      scheduleDraw();
      scheduleLists();
    }
  };
  socket.onclose = () => {
    status.className = "status closed";
    status.textContent = "reconnecting";
    setTimeout(() => connect(Math.min(delayMs * 2, 30000)), delayMs); // backoff, as docs/api.md asks
  };
}

// --- drawing --------------------------------------------------------------------------------

function ensureRef() {
  if (ref) return;
  const badge = [...fleet.badges.values()].find((b) => b.position);
  if (badge) ref = { lat: badge.position.lat, lon: badge.position.lon };
  else if (fleet.geofences.length) {
    const [lon, lat] = fleet.geofences[0].geometry.coordinates[0][0];
    ref = { lat, lon };
  }
}

function fit() {
  if (!ref) return;
  const points = [];
  for (const fence of fleet.geofences) for (const ring of polygonRings(ref, fence.geometry)) points.push(...ring);
  for (const badge of fleet.badges.values()) {
    if (badge.position) points.push(project(ref, badge.position.lat, badge.position.lon));
  }
  view = fitView(points, canvas.clientWidth, canvas.clientHeight);
  scheduleDraw();
}

let drawPending = false;
function scheduleDraw() {
  if (drawPending) return;
  drawPending = true;
  requestAnimationFrame(() => { drawPending = false; draw(); });
}

function draw() {
  const ratio = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.round(w * ratio) || canvas.height !== Math.round(h * ratio)) {
    canvas.width = Math.round(w * ratio);
    canvas.height = Math.round(h * ratio);
  }
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  ctx.clearRect(0, 0, w, h);
  if (!ref || !view) return;
  const pixel = (p) => toPixel(view, w, h, p.x, p.y);

  for (const fence of fleet.geofences) {
    const restricted = fence.kind === "restricted";
    ctx.beginPath();
    for (const ring of polygonRings(ref, fence.geometry)) {
      ring.forEach((p, i) => { const { px, py } = pixel(p); i ? ctx.lineTo(px, py) : ctx.moveTo(px, py); });
      ctx.closePath();
    }
    ctx.setLineDash(restricted ? [] : [8, 5]);
    ctx.lineWidth = 2;
    ctx.strokeStyle = restricted ? "#d62828" : "#2a9d58";
    if (restricted) { ctx.fillStyle = "rgba(214, 40, 40, 0.15)"; ctx.fill("evenodd"); }
    ctx.stroke();
    ctx.setLineDash([]);
    const label = pixel(polygonRings(ref, fence.geometry)[0][0]);
    ctx.fillStyle = ctx.strokeStyle;
    ctx.font = "12px system-ui, sans-serif";
    ctx.fillText(fence.name, label.px + 4, label.py - 4);
  }

  if (track.length > 1) {
    ctx.beginPath();
    track.forEach((p, i) => { const { px, py } = pixel(p); i ? ctx.lineTo(px, py) : ctx.moveTo(px, py); });
    ctx.strokeStyle = "#1d4ed8";
    ctx.lineWidth = 2;
    ctx.stroke();
  }

  const alarms = fleet.openAlarmBadges();
  for (const badge of fleet.badges.values()) {
    if (!badge.position) continue;
    if (badge.trail.length > 1) {
      ctx.beginPath();
      badge.trail.forEach((t, i) => {
        const { px, py } = pixel(project(ref, t.lat, t.lon));
        i ? ctx.lineTo(px, py) : ctx.moveTo(px, py);
      });
      ctx.strokeStyle = "rgba(75, 85, 99, 0.45)";
      ctx.lineWidth = 1;
      ctx.stroke();
    }
    const { px, py } = pixel(project(ref, badge.position.lat, badge.position.lon));
    const radius = (badge.position.accuracy_m || 0) * view.pxPerM;
    if (radius > 2) {
      ctx.beginPath();
      ctx.arc(px, py, radius, 0, 2 * Math.PI);
      ctx.fillStyle = "rgba(29, 78, 216, 0.10)";
      ctx.fill();
      ctx.strokeStyle = "rgba(29, 78, 216, 0.35)";
      ctx.stroke();
    }
    if (badge.position.heading_deg != null) {
      const a = (badge.position.heading_deg * Math.PI) / 180; // clockwise from north
      ctx.beginPath();
      ctx.moveTo(px, py);
      ctx.lineTo(px + 12 * Math.sin(a), py - 12 * Math.cos(a));
      ctx.strokeStyle = "#111827";
      ctx.lineWidth = 1.5;
      ctx.stroke();
    }
    ctx.beginPath();
    ctx.arc(px, py, badge.dev_eui === selected ? 6 : 4.5, 0, 2 * Math.PI);
    ctx.fillStyle = alarms.has(badge.dev_eui) ? "#d62828" : "#1d4ed8";
    ctx.fill();
    ctx.fillStyle = "#111827";
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillText(badge.name, px + 7, py + 4);
  }

  const bar = scaleBar(view.pxPerM);
  ctx.fillStyle = "#111827";
  ctx.fillRect(w - 20 - bar.px, h - 24, bar.px, 3);
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillText(bar.label, w - 20 - bar.px, h - 30);
}

// --- lists ----------------------------------------------------------------------------------

let listsPending = false;
function scheduleLists() {
  if (listsPending) return;
  listsPending = true;
  setTimeout(() => { listsPending = false; renderLists(); }, 500);
}

function describe(alert) {
  const d = alert.details || {};
  switch (alert.type) {
    case "geofence_enter": return `entered ${d.geofence_name || "zone"}${d.late ? " (late)" : ""}`;
    case "geofence_exit": return `left ${d.geofence_name || "zone"}${d.late ? " (late)" : ""}`;
    case "low_battery": return `battery ${d.battery_pct} %`;
    case "no_motion": return `no step for ${Math.round(d.still_s / 60)} min`;
    default: return alert.type.replace("_", " ");
  }
}

function renderLists() {
  const now = Date.now();
  const alarms = fleet.openAlarmBadges();
  const list = document.getElementById("alerts");
  list.replaceChildren(...fleet.alerts.slice(0, 100).map((alert) => {
    const item = document.createElement("li");
    const alarm = isAlarm(alert);
    item.className = `${alarm ? "alarm" : ""} ${alert.acknowledged_at ? "acked" : ""}`;
    const badge = fleet.badges.get(alert.badge);
    item.append(
      span("time", new Date(alert.time).toLocaleTimeString()),
      span("type", badge ? badge.name : alert.badge),
      span("what", describe(alert)),
    );
    if (alarm && !alert.acknowledged_at) {
      const button = document.createElement("button");
      button.textContent = "acknowledge";
      button.onclick = () => acknowledge(alert);
      item.append(button);
    }
    item.onclick = (event) => { if (event.target.tagName !== "BUTTON") select(alert.badge); };
    return item;
  }));

  const badges = [...fleet.badges.values()].sort((a, b) => a.name.localeCompare(b.name));
  document.getElementById("badge-count").textContent = `(${badges.length})`;
  document.querySelector("#badges tbody").replaceChildren(...badges.map((badge) => {
    const row = document.createElement("tr");
    row.className = `${badge.dev_eui === selected ? "selected" : ""} ${alarms.has(badge.dev_eui) ? "alarm" : ""}`;
    const seen = badge.last_uplink_at || (badge.position && badge.position.time); // reception: liveness
    const accuracy = badge.position && badge.position.accuracy_m != null ? `${badge.position.accuracy_m.toFixed(1)} m` : "—";
    for (const text of [badge.name, age(seen, now), badge.battery_pct == null ? "—" : `${badge.battery_pct} %`, accuracy]) {
      const cell = document.createElement("td");
      cell.textContent = text;
      row.append(cell);
    }
    row.title = badge.wearer ? `${badge.dev_eui} · ${badge.wearer}` : badge.dev_eui;
    row.onclick = () => select(badge.dev_eui);
    return row;
  }));
}

function span(className, text) {
  const element = document.createElement("span");
  element.className = className;
  element.textContent = text;
  return element;
}

async function acknowledge(alert) {
  const problem = document.getElementById("ack-error");
  try {
    const acknowledged = await api(`/alerts/${alert.id}/ack`, { method: "POST", body: "{}" });
    fleet.setAlerts([acknowledged]);
    problem.hidden = true;
  } catch (error) {
    problem.hidden = false;
    problem.textContent = error.status === 403
      ? "This key may not acknowledge alerts (admin or operator only)."
      : `Could not acknowledge: ${error.message}`;
    if (error.status === 409) fleet.setAlerts([{ ...alert, acknowledged_at: new Date().toISOString() }]);
  }
  renderLists();
  scheduleDraw();
}

async function select(devEui) {
  selected = devEui;
  track = [];
  renderLists();
  scheduleDraw();
  // The half hour up to the badge's newest position (not the wall clock: a badge silent for an
  // hour still shows where it went last).
  const badge = fleet.badges.get(devEui);
  const endMs = badge && badge.position ? Date.parse(badge.position.time) + 1000 : Date.now();
  const range = `start=${encodeURIComponent(new Date(endMs - TRACK_MINUTES * 60000).toISOString())}` +
    `&end=${encodeURIComponent(new Date(endMs).toISOString())}`;
  const smooth = document.getElementById("smooth").checked;
  try {
    const body = await api(`/badges/${devEui}/track?${range}&smooth=${smooth}`);
    if (selected !== devEui) return;
    track = body.features.map((f) => project(ref, f.geometry.coordinates[1], f.geometry.coordinates[0]));
  } catch (error) {
    track = [];
  }
  scheduleDraw();
}

function offerEvacuation(facility) {
  const button = document.getElementById("evacuate");
  button.hidden = false;
  button.onclick = async () => {
    if (!confirm(`Alert EVERY wearer of ${facility.name} to evacuate?`)) return;
    const report = document.getElementById("evacuation");
    report.hidden = false;
    report.className = "";
    report.textContent = "Sending the evacuation alert…";
    try {
      const result = await api(`/facilities/${facility.id}/evacuate`, { method: "POST", body: "{}" });
      const names = result.unreached.map((item) => (fleet.badges.get(item.badge) || { name: item.badge }).name);
      report.textContent = `Evacuation alert queued for ${result.queued} badge(s).` + (names.length
        ? ` ${names.length} could not be told, find them another way: ${names.join(", ")}.` : "");
      report.className = names.length ? "error" : "";
    } catch (error) {
      report.className = "error";
      report.textContent = error.status === 403
        ? "This key may not evacuate (admin or operator only)."
        : `Evacuation failed: ${error.message}`;
    }
  };
}

// --- interaction ----------------------------------------------------------------------------

let drag = null;
canvas.addEventListener("pointerdown", (event) => {
  drag = { x: event.offsetX, y: event.offsetY, moved: false };
  canvas.setPointerCapture(event.pointerId);
});
canvas.addEventListener("pointermove", (event) => {
  if (!drag || !view) return;
  const dx = event.offsetX - drag.x, dy = event.offsetY - drag.y;
  if (Math.abs(dx) + Math.abs(dy) > 2) drag.moved = true;
  view = { ...view, cx: view.cx - dx / view.pxPerM, cy: view.cy + dy / view.pxPerM };
  drag.x = event.offsetX;
  drag.y = event.offsetY;
  scheduleDraw();
});
canvas.addEventListener("pointerup", (event) => {
  const click = drag && !drag.moved;
  drag = null;
  if (!click || !view || !ref) return;
  const at = toMetres(view, canvas.clientWidth, canvas.clientHeight, event.offsetX, event.offsetY);
  const badge = fleet.nearest(ref, at.x, at.y, 10 / view.pxPerM);
  if (badge) select(badge.dev_eui);
});
canvas.addEventListener("wheel", (event) => {
  event.preventDefault();
  if (!view) return;
  view = zoomAt(view, canvas.clientWidth, canvas.clientHeight, event.offsetX, event.offsetY, Math.exp(-event.deltaY / 500));
  scheduleDraw();
}, { passive: false });
document.getElementById("fit").onclick = fit;
document.getElementById("smooth").onchange = () => { if (selected) select(selected); };
window.addEventListener("resize", scheduleDraw);
setInterval(async () => { // battery and last-seen are not on the stream
  try { fleet.setBadges(await allBadges()); renderLists(); } catch { /* the next round retries */ }
}, 30000);

if (token) load(); else login();
