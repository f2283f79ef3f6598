// The control room: the REST lists seed the fleet, the WebSocket keeps it current (docs/api.md),
// a Leaflet map draws it (vendor/, no build step). The model is in map.js.
//
// The API key comes from the URL fragment (`/dashboard/#token=...`, never sent to the server
// nor logged) or a prompt, and is kept for the browser tab only (sessionStorage). The fragment
// may also name a badge to select: `#token=...&badge=<DevEUI>` or `#badge=<DevEUI>`.

import {
  Fleet, MUSTER_STATUSES, ZONE_KINDS, age, describeRefusal, elapsed, isAlarm, musterOrder, polygonFromRings,
  positionAt, trackPoints, zoneStyle,
} from "./map.js";

const API = "/api/v1";
const TRACK_MINUTES = 30;
const REPLAY_MINUTES = 30;
const MUSTER_REFRESH_MS = 10000;
const fleet = new Fleet();
let token = takeToken();
let facility = null; // the facility in view when the key sees exactly one
let canEdit = false; // an admin (or operator) key with one facility in view: the zone editor
let selected = null; // DevEUI
let socket = null;

L.PM.setOptIn(true); // only the zones are editable, never the badges' markers and circles
const map = L.map("map", { zoomSnap: 0.25, maxZoom: 22, keyboard: true, pmIgnore: false }).setView([0, 0], 2);
const zoneLayer = L.featureGroup().addTo(map);
const trailLayer = L.layerGroup().addTo(map);
const trackLayer = L.layerGroup().addTo(map);
const badgeLayer = L.layerGroup().addTo(map);
const badgeViews = new Map(); // dev_eui -> {marker, circle, trail}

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
  constructor(status, detail) { super(describeRefusal(detail)); this.status = status; }
}

async function request(path, options = {}) {
  const response = await fetch(API + path, {
    ...options, headers: { Authorization: `Bearer ${token}`, "Content-Type": "application/json" },
  });
  if (!response.ok) {
    const body = await response.json().catch(() => ({}));
    throw new ApiError(response.status, body.detail || response.statusText);
  }
  return response;
}

async function api(path, options = {}) {
  return (await request(path, options)).json();
}

/** A file of the API (a site plan, a CSV record) as a Blob: it needs the key, so no plain link. */
async function apiBlob(path) {
  return (await request(path)).blob();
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
    // One facility in view (admin and manager keys): its basemap, zone editor and evacuation.
    // An operator sees several, and the API names one explicitly; the page does not guess which.
    facility = facilities.length === 1 ? facilities[0] : null;
    const shown = facility || facilities.find((f) => f.origin) || facilities[0];
    if (shown) document.getElementById("facility").textContent = shown.name;
    fleet.setGeofences(geofences);
    fleet.setBadges(badges);
    fleet.setAlerts(alerts.items);
    if (facility) {
      const me = await api("/me");
      canEdit = me.role === "admin" || me.role === "operator";
      await showBasemap(facility);
      offerEvacuation(facility);
      if (canEdit) enableZoneEditor();
      await resumeEvacuation(facility);
    }
    drawZones();
    drawBadges();
    fit(shown);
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
    if (changed === "muster") renderMuster();
    else if (changed) {
      if (!timeTravel.on) drawBadges();
      scheduleLists();
    }
  };
  socket.onclose = () => {
    status.className = "status closed";
    status.textContent = "reconnecting";
    setTimeout(() => connect(Math.min(delayMs * 2, 30000)), delayMs); // backoff, as docs/api.md asks
  };
}

// --- the map --------------------------------------------------------------------------------

/** The facility's basemap: its tile server and/or its site plan (georeferenced by its corners);
 *  with neither, the plain background (works offline). */
async function showBasemap(shownFacility) {
  const basemap = await api(`/facilities/${shownFacility.id}/basemap`);
  if (basemap.tile_url) {
    L.tileLayer(basemap.tile_url, { attribution: basemap.tile_attribution || "", maxZoom: 22, maxNativeZoom: 19 }).addTo(map);
  }
  if (basemap.site_plan) {
    const plan = basemap.site_plan;
    const url = URL.createObjectURL(await apiBlob(`/facilities/${shownFacility.id}/site-plan`));
    L.imageOverlay(url, [[plan.south, plan.west], [plan.north, plan.east]], {
      alt: `site plan of ${shownFacility.name}`, opacity: 0.9,
    }).addTo(map).bringToBack();
  }
}

function fit(shownFacility) {
  const bounds = L.latLngBounds([]);
  for (const layer of zoneLayer.getLayers()) bounds.extend(layer.getBounds());
  for (const badge of fleet.badges.values()) if (badge.position) bounds.extend([badge.position.lat, badge.position.lon]);
  if (bounds.isValid()) map.fitBounds(bounds, { padding: [40, 40], maxZoom: 19 });
  else if (shownFacility && shownFacility.origin) map.setView([shownFacility.origin.lat, shownFacility.origin.lon], 17);
}

function drawZones() {
  zoneLayer.clearLayers();
  for (const fence of fleet.geofences) {
    const rings = fence.geometry.coordinates.map((ring) => ring.slice(0, -1).map(([lon, lat]) => [lat, lon]));
    const layer = L.polygon(rings, { ...zoneStyle(fence.kind), pmIgnore: !canEdit });
    layer.fence = fence;
    layer.bindTooltip(`${fence.name} · ${(ZONE_KINDS[fence.kind] || { label: fence.kind }).label}`, {
      permanent: true, direction: "center", className: "zone-label",
    });
    if (canEdit) layer.on("pm:edit", () => saveZoneShape(layer)); // each vertex moved, added or removed
    zoneLayer.addLayer(layer);
  }
}

function badgeIcon(badge, alarm, heading) {
  const classes = ["badge-icon", alarm ? "alarm" : "", badge.dev_eui === selected ? "selected" : ""].join(" ");
  const arrow = heading == null ? "" : `<span class="heading" style="transform: rotate(${heading}deg)"></span>`;
  return L.divIcon({
    className: classes, iconSize: [16, 16],
    html: `${arrow}<span class="dot">${alarm ? "!" : ""}</span><span class="name"></span>`,
  });
}

/** Every badge at the positions shown: the live ones, or those of the time-travel instant. */
function drawBadges() {
  const alarms = fleet.openAlarmBadges();
  const seen = new Set();
  for (const badge of fleet.badges.values()) {
    const position = timeTravel.on ? timeTravel.positions.get(badge.dev_eui) : badge.position;
    if (!position) continue;
    seen.add(badge.dev_eui);
    const latlng = [position.lat, position.lon];
    let view = badgeViews.get(badge.dev_eui);
    if (!view) {
      view = {
        circle: L.circle(latlng, { radius: 1, color: "#1d4ed8", weight: 1, opacity: 0.4, fillOpacity: 0.1, interactive: false }),
        trail: L.polyline([], { color: "#4b5563", weight: 1, opacity: 0.5, interactive: false }),
        marker: L.marker(latlng, { keyboard: true, title: badge.name, alt: badge.name, riseOnHover: true }),
      };
      view.marker.on("click", () => select(badge.dev_eui));
      badgeViews.set(badge.dev_eui, view);
      badgeLayer.addLayer(view.circle);
      trailLayer.addLayer(view.trail);
      badgeLayer.addLayer(view.marker);
    }
    const alarm = alarms.has(badge.dev_eui);
    view.marker.setIcon(badgeIcon(badge, alarm, position.heading_deg));
    view.marker.setLatLng(latlng);
    const element = view.marker.getElement();
    element.querySelector(".name").textContent = alarm ? `${badge.name} (alarm)` : badge.name;
    Object.assign(element.dataset, { badge: badge.dev_eui, lat: position.lat, lon: position.lon, time: position.time });
    element.setAttribute("aria-label", `${badge.name}${alarm ? ", open alarm" : ""}`);
    view.circle.setLatLng(latlng).setRadius(position.accuracy_m || 0);
    view.trail.setLatLngs(timeTravel.on ? [] : badge.trail.map((t) => [t.lat, t.lon]));
  }
  for (const [devEui, view] of badgeViews) {
    if (seen.has(devEui)) continue;
    badgeLayer.removeLayer(view.marker).removeLayer(view.circle);
    trailLayer.removeLayer(view.trail);
    badgeViews.delete(devEui);
  }
}

// --- zone editor (admins) -------------------------------------------------------------------

let pendingZone = null; // a drawn polygon waiting for its name and kind

function enableZoneEditor() {
  map.pm.addControls({
    position: "topleft", drawMarker: false, drawCircleMarker: false, drawPolyline: false, drawCircle: false,
    drawText: false, drawRectangle: true, drawPolygon: true, editMode: true, dragMode: false, cutPolygon: false,
    removalMode: true, rotateMode: false,
  });
  map.on("pm:create", (event) => {
    if (pendingZone) pendingZone.remove();
    pendingZone = event.layer;
    const form = document.getElementById("zone-form");
    form.hidden = false;
    document.getElementById("zone-name").focus();
  });
  map.on("pm:remove", (event) => deleteZone(event.layer));
  const form = document.getElementById("zone-form");
  form.onsubmit = async (event) => {
    event.preventDefault();
    if (!pendingZone) return;
    const body = {
      name: document.getElementById("zone-name").value.trim(),
      kind: document.getElementById("zone-kind").value,
      geometry: polygonFromRings(pendingZone.getLatLngs()),
    };
    try {
      const fence = await api("/geofences", { method: "POST", body: JSON.stringify(body) });
      fleet.setGeofences([...fleet.geofences, fence]);
      closeZoneForm();
      zoneProblem(null);
      drawZones();
    } catch (error) {
      zoneProblem(error);
    }
  };
  document.getElementById("zone-cancel").onclick = () => { closeZoneForm(); zoneProblem(null); };
}

function closeZoneForm() {
  if (pendingZone) pendingZone.remove();
  pendingZone = null;
  const form = document.getElementById("zone-form");
  form.hidden = true;
  form.reset();
}

/** The server's refusal where the user is drawing (its validation message), or nothing. */
function zoneProblem(error) {
  const problem = document.getElementById("zone-error");
  problem.hidden = !error;
  problem.textContent = error ? (error.status === 403 ? "This key may not change zones (admin only)." : `Refused: ${error.message}`) : "";
}

async function saveZoneShape(layer) {
  const { fence } = layer;
  const body = { name: fence.name, kind: fence.kind, geometry: polygonFromRings(layer.getLatLngs()) };
  try {
    const changed = await api(`/geofences/${fence.id}`, { method: "PUT", body: JSON.stringify(body) });
    fleet.setGeofences(fleet.geofences.map((f) => (f.id === changed.id ? changed : f)));
    layer.fence = changed;
    zoneProblem(null);
  } catch (error) {
    zoneProblem(error);
    redrawZonesAfterEdit(); // the stored shape back
  }
}

async function deleteZone(layer) {
  try {
    await api(`/geofences/${layer.fence.id}`, { method: "DELETE" });
    fleet.setGeofences(fleet.geofences.filter((f) => f.id !== layer.fence.id));
    zoneProblem(null);
  } catch (error) {
    zoneProblem(error);
    drawZones();
  }
}

/** Redraw the zones, keeping the edit mode on if it was (Geoman enables the layers it knew). */
function redrawZonesAfterEdit() {
  const editing = map.pm.globalEditModeEnabled();
  if (editing) map.pm.disableGlobalEditMode();
  drawZones();
  if (editing) map.pm.enableGlobalEditMode();
}

// --- time travel ----------------------------------------------------------------------------

const timeTravel = { on: false, at: null, positions: new Map(), replay: null };

function setTimeTravel(on) {
  timeTravel.on = on;
  const button = document.getElementById("time-mode");
  button.setAttribute("aria-pressed", String(on));
  button.textContent = on ? "● back to live" : "time travel";
  document.getElementById("time-controls").hidden = !on;
  stopReplay();
  if (on) readInstant(); else { timeTravel.positions.clear(); drawBadges(); }
  showReplayControls();
}

function sliderInstant() {
  return new Date(Date.now() - Number(document.getElementById("time-slider").value) * 60000);
}

let instantTimer = null;
function scheduleInstant() {
  document.getElementById("time-label").textContent = sliderInstant().toLocaleString();
  clearTimeout(instantTimer);
  instantTimer = setTimeout(readInstant, 250);
}

/** Every badge of the facility at the slider's instant (`/positions?at=`, audited). */
let instantReads = 0;
async function readInstant() {
  stopReplay();
  const slider = document.getElementById("time-slider");
  const minutesBack = slider.value;
  const at = sliderInstant();
  const read = ++instantReads;
  document.getElementById("time-label").textContent = at.toLocaleString();
  const body = await api(`/positions?at=${encodeURIComponent(at.toISOString())}`);
  // Switched off, or the slider moved on (its own read is coming): not this instant.
  if (!timeTravel.on || read !== instantReads || slider.value !== minutesBack) return;
  timeTravel.at = at;
  timeTravel.positions = new Map(body.positions.map((p) => [p.badge, p]));
  const label = document.getElementById("time-label");
  label.textContent = `${at.toLocaleString()} · ${body.positions.length} badge(s)`;
  label.dataset.minutesBack = minutesBack; // the instant shown
  drawBadges();
}

function showReplayControls() {
  document.getElementById("replay").hidden = !(timeTravel.on && selected);
}

/** Replay the selected badge's track from the slider's instant on, `speed` times real time. */
async function startReplay() {
  const devEui = selected;
  const start = sliderInstant();
  const end = new Date(Math.min(Date.now(), start.getTime() + REPLAY_MINUTES * 60000));
  const smooth = document.getElementById("smooth").checked;
  const range = `start=${encodeURIComponent(start.toISOString())}&end=${encodeURIComponent(end.toISOString())}`;
  const points = trackPoints(await api(`/badges/${devEui}/track?${range}&smooth=${smooth}`));
  const label = document.getElementById("replay-label");
  if (points.length === 0) { label.textContent = "no track in the 30 minutes from this instant"; return; }
  timeTravel.replay = { devEui, points, tMs: points[0].t_ms, lastFrameMs: null };
  document.getElementById("replay-play").setAttribute("aria-pressed", "true");
  document.getElementById("replay-play").textContent = "❚❚ pause";
  trackLayer.clearLayers();
  L.polyline(points.map((p) => [p.lat, p.lon]), { color: "#7c3aed", weight: 2, interactive: false }).addTo(trackLayer);
  requestAnimationFrame(replayFrame);
}

function replayFrame(frameMs) {
  const replay = timeTravel.replay;
  if (!replay || replay.paused) return;
  if (replay.lastFrameMs != null) replay.tMs += (frameMs - replay.lastFrameMs) * Number(document.getElementById("replay-speed").value);
  replay.lastFrameMs = frameMs;
  const last = replay.points[replay.points.length - 1];
  const here = positionAt(replay.points, replay.tMs);
  const time = new Date(Math.min(replay.tMs, last.t_ms)).toISOString();
  timeTravel.positions.set(replay.devEui, { ...(timeTravel.positions.get(replay.devEui) || {}), lat: here.lat, lon: here.lon, time });
  document.getElementById("replay-label").textContent = `${new Date(time).toLocaleTimeString()} (${here.index + 1}/${replay.points.length})`;
  drawBadges();
  if (replay.tMs >= last.t_ms) { pauseReplay(true); return; }
  requestAnimationFrame(replayFrame);
}

function pauseReplay(finished = false) {
  const replay = timeTravel.replay;
  if (!replay) return;
  replay.paused = true;
  replay.lastFrameMs = null;
  if (finished) timeTravel.replay = null;
  const button = document.getElementById("replay-play");
  button.setAttribute("aria-pressed", "false");
  button.textContent = finished ? "▶ replay" : "▶ resume";
}

function stopReplay() {
  if (timeTravel.replay) pauseReplay(true);
}

function toggleReplay() {
  const replay = timeTravel.replay;
  if (!replay) { startReplay(); return; }
  if (replay.paused) {
    replay.paused = false;
    document.getElementById("replay-play").setAttribute("aria-pressed", "true");
    document.getElementById("replay-play").textContent = "❚❚ pause";
    requestAnimationFrame(replayFrame);
  } else pauseReplay();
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
    const who = document.createElement("button");
    who.type = "button";
    who.className = "link type";
    who.textContent = `${alarm ? "⚠ " : ""}${badge ? badge.name : alert.badge}`;
    who.title = "show this badge on the map";
    who.onclick = () => select(alert.badge);
    item.append(span("time", new Date(alert.time).toLocaleTimeString()), who, span("what", describe(alert)));
    if (alarm && !alert.acknowledged_at) {
      const button = document.createElement("button");
      button.type = "button";
      button.className = "ack";
      button.textContent = "acknowledge";
      button.onclick = () => acknowledge(alert);
      item.append(button);
    }
    return item;
  }));

  const badges = [...fleet.badges.values()].sort((a, b) => a.name.localeCompare(b.name));
  document.getElementById("badge-count").textContent = `(${badges.length})`;
  document.querySelector("#badges tbody").replaceChildren(...badges.map((badge) => {
    const row = document.createElement("tr");
    const alarm = alarms.has(badge.dev_eui);
    row.className = `${badge.dev_eui === selected ? "selected" : ""} ${alarm ? "alarm" : ""}`;
    const seen = badge.last_uplink_at || (badge.position && badge.position.time); // reception: liveness
    const accuracy = badge.position && badge.position.accuracy_m != null ? `${badge.position.accuracy_m.toFixed(1)} m` : "—";
    const name = document.createElement("td");
    const button = document.createElement("button");
    button.type = "button";
    button.className = "link";
    button.textContent = alarm ? `⚠ ${badge.name}` : badge.name;
    button.onclick = () => select(badge.dev_eui);
    name.append(button);
    row.append(name);
    for (const text of [age(seen, now), badge.battery_pct == null ? "—" : `${badge.battery_pct} %`, accuracy]) {
      const cell = document.createElement("td");
      cell.textContent = text;
      row.append(cell);
    }
    row.title = badge.wearer ? `${badge.dev_eui} · ${badge.wearer}` : badge.dev_eui;
    row.dataset.badge = badge.dev_eui;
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
  drawBadges();
}

/** Select a badge: highlighted, centred, its last half hour drawn (live) or replayable (time travel). */
async function select(devEui) {
  selected = devEui;
  trackLayer.clearLayers();
  stopReplay();
  renderLists();
  drawBadges();
  showReplayControls();
  const badge = fleet.badges.get(devEui);
  const shown = timeTravel.on ? timeTravel.positions.get(devEui) : badge && badge.position;
  if (shown) map.panTo([shown.lat, shown.lon]);
  if (timeTravel.on) return;
  // The half hour up to the badge's newest position (not the wall clock: a badge silent for an
  // hour still shows where it went last).
  const endMs = badge && badge.position ? Date.parse(badge.position.time) + 1000 : Date.now();
  const range = `start=${encodeURIComponent(new Date(endMs - TRACK_MINUTES * 60000).toISOString())}` +
    `&end=${encodeURIComponent(new Date(endMs).toISOString())}`;
  const smooth = document.getElementById("smooth").checked;
  try {
    const points = trackPoints(await api(`/badges/${devEui}/track?${range}&smooth=${smooth}`));
    if (selected !== devEui || timeTravel.on) return;
    L.polyline(points.map((p) => [p.lat, p.lon]), { color: "#1d4ed8", weight: 2, interactive: false }).addTo(trackLayer);
  } catch (error) {
    trackLayer.clearLayers();
  }
}

// --- evacuation and muster ------------------------------------------------------------------

function offerEvacuation(shownFacility) {
  const button = document.getElementById("evacuate");
  button.hidden = false;
  button.onclick = async () => {
    if (!confirm(`Alert EVERY wearer of ${shownFacility.name} to evacuate?`)) return;
    const report = document.getElementById("evacuation");
    report.hidden = false;
    report.className = "";
    report.textContent = "Sending the evacuation alert…";
    try {
      const result = await api(`/facilities/${shownFacility.id}/evacuate`, { method: "POST", body: "{}" });
      const names = result.unreached.map((item) => (fleet.badges.get(item.badge) || { name: item.badge }).name);
      report.textContent = `Evacuation alert queued for ${result.queued} badge(s).` + (names.length
        ? ` ${names.length} could not be told, find them another way: ${names.join(", ")}.` : "");
      report.className = names.length ? "error" : "";
      if (result.evacuation_id) await openMuster(result.evacuation_id);
    } catch (error) {
      report.className = "error";
      report.textContent = error.status === 403
        ? "This key may not evacuate (admin or operator only)."
        : `Evacuation failed: ${error.message}`;
    }
  };
}

/** An evacuation still running when the page opens: its board. */
async function resumeEvacuation(shownFacility) {
  const running = await api(`/evacuations?facility=${shownFacility.id}&active=true`);
  if (running.length) await openMuster(running[0].id);
}

let musterTimer = null;
async function openMuster(evacuationId) {
  fleet.muster = await api(`/evacuations/${evacuationId}`);
  renderMuster();
  clearInterval(musterTimer);
  // Ages grow and badges fall silent between messages: the board is read again now and then.
  musterTimer = setInterval(async () => {
    if (!fleet.muster || fleet.muster.ended_at) { clearInterval(musterTimer); return; }
    try { fleet.muster = await api(`/evacuations/${fleet.muster.id}`); renderMuster(); } catch { /* next round */ }
  }, MUSTER_REFRESH_MS);
}

function renderMuster() {
  const muster = fleet.muster;
  const section = document.getElementById("muster");
  if (!muster) { section.hidden = true; return; }
  section.hidden = false;
  section.className = muster.ended_at ? "ended" : "";
  section.dataset.evacuation = muster.id;
  const untilMs = muster.ended_at ? Date.parse(muster.ended_at) : Date.now();
  document.getElementById("muster-elapsed").textContent =
    `· ${elapsed((untilMs - Date.parse(muster.started_at)) / 1000)}${muster.ended_at ? " · ended" : ""}`;
  const { counts } = muster;
  document.getElementById("muster-counts").textContent = ["in_danger", "unknown", "safe"]
    .map((status) => `${MUSTER_STATUSES[status].icon} ${counts[status]} ${MUSTER_STATUSES[status].label}`).join(" · ");
  document.getElementById("muster-board").replaceChildren(...musterOrder(muster.badges).map((entry) => {
    const item = document.createElement("li");
    const status = MUSTER_STATUSES[entry.status] || MUSTER_STATUSES.unknown;
    item.className = entry.status;
    item.dataset.badge = entry.badge;
    item.dataset.status = entry.status;
    const button = document.createElement("button");
    button.type = "button";
    button.title = entry.lat == null ? "no position known" : "show on the map";
    const radius = entry.accuracy_m == null ? "" : ` ±${entry.accuracy_m.toFixed(0)} m`;
    button.append(span("state", `${status.icon} ${status.label}`), span("who", entry.name || entry.badge),
      span("age", entry.age_s == null ? "no position" : `${age(new Date(Date.now() - entry.age_s * 1000).toISOString(), Date.now())}${radius}`));
    button.onclick = () => showMusterEntry(entry);
    item.append(button);
    return item;
  }));
  const end = document.getElementById("muster-end");
  end.hidden = Boolean(muster.ended_at) || !canEdit;
}

function showMusterEntry(entry) {
  if (timeTravel.on) setTimeTravel(false);
  select(entry.badge);
  if (entry.lat != null) map.setView([entry.lat, entry.lon], Math.max(map.getZoom(), 19));
}

async function endMuster() {
  const muster = fleet.muster;
  if (!muster || !confirm("End the evacuation? The board is kept as a record.")) return;
  try {
    fleet.muster = await api(`/evacuations/${muster.id}/end`, { method: "POST", body: "{}" });
  } catch (error) {
    document.getElementById("evacuation").hidden = false;
    document.getElementById("evacuation").className = "error";
    document.getElementById("evacuation").textContent = `Could not end the evacuation: ${error.message}`;
  }
  renderMuster();
}

async function downloadMusterCsv() {
  const muster = fleet.muster;
  if (!muster) return;
  const link = document.createElement("a");
  link.href = URL.createObjectURL(await apiBlob(`/evacuations/${muster.id}/csv`));
  link.download = `evacuation-${muster.id}.csv`;
  link.click();
}

// --- wiring ---------------------------------------------------------------------------------

document.getElementById("fit").onclick = () => fit(facility);
document.getElementById("smooth").onchange = () => { if (selected && !timeTravel.on) select(selected); };
document.getElementById("time-mode").onclick = () => setTimeTravel(!timeTravel.on);
document.getElementById("time-slider").oninput = scheduleInstant;
document.getElementById("replay-play").onclick = toggleReplay;
document.getElementById("muster-end").onclick = endMuster;
document.getElementById("muster-csv").onclick = downloadMusterCsv;
document.addEventListener("keydown", (event) => {
  if (event.key === "Escape" && !document.getElementById("zone-form").hidden) { closeZoneForm(); zoneProblem(null); }
});
setInterval(async () => { // battery and last-seen are not on the stream
  try { fleet.setBadges(await allBadges()); renderLists(); if (!timeTravel.on) drawBadges(); } catch { /* the next round retries */ }
}, 30000);
setInterval(() => { if (fleet.muster && !fleet.muster.ended_at) renderMuster(); }, 1000); // the elapsed time

if (token) load(); else login();
