// The dashboard's model and geometry, free of the DOM so that node can test it
// (tests/dashboard/map.test.mjs). dashboard.js draws it and wires it to the API.
//
// Positions are projected onto a local tangent plane about a reference point (equirectangular:
// metres east x, north y). Across a facility (a few km) the error against pymap3d's ENU is
// far below a pixel, and it needs no map tiles or network: the dashboard works offline.

const EARTH_RADIUS_M = 6371008.8; // mean Earth radius (IUGG)
const DEG = Math.PI / 180;

/** Metres east/north of `ref` for a WGS84 `lat`/`lon` (degrees). */
export function project(ref, lat, lon) {
  return {
    x: (lon - ref.lon) * DEG * EARTH_RADIUS_M * Math.cos(ref.lat * DEG),
    y: (lat - ref.lat) * DEG * EARTH_RADIUS_M,
  };
}

/** The inverse of `project`. */
export function unproject(ref, x, y) {
  return {
    lat: ref.lat + y / (EARTH_RADIUS_M * DEG),
    lon: ref.lon + x / (EARTH_RADIUS_M * DEG * Math.cos(ref.lat * DEG)),
  };
}

/** A view: the metres at the canvas centre and the scale (pixels per metre). */
export function fitView(points, widthPx, heightPx, paddingPx = 40, minSpanM = 100) {
  if (points.length === 0) return { cx: 0, cy: 0, pxPerM: Math.min(widthPx, heightPx) / (2 * minSpanM) };
  let minX = Infinity, maxX = -Infinity, minY = Infinity, maxY = -Infinity;
  for (const p of points) {
    minX = Math.min(minX, p.x); maxX = Math.max(maxX, p.x);
    minY = Math.min(minY, p.y); maxY = Math.max(maxY, p.y);
  }
  const spanX = Math.max(maxX - minX, minSpanM);
  const spanY = Math.max(maxY - minY, minSpanM);
  const usableW = Math.max(widthPx - 2 * paddingPx, 1);
  const usableH = Math.max(heightPx - 2 * paddingPx, 1);
  return { cx: (minX + maxX) / 2, cy: (minY + maxY) / 2, pxPerM: Math.min(usableW / spanX, usableH / spanY) };
}

/** Canvas pixel of local metres (y grows downwards on the canvas, northwards in metres). */
export function toPixel(view, widthPx, heightPx, x, y) {
  return { px: widthPx / 2 + (x - view.cx) * view.pxPerM, py: heightPx / 2 - (y - view.cy) * view.pxPerM };
}

/** Local metres of a canvas pixel. */
export function toMetres(view, widthPx, heightPx, px, py) {
  return { x: view.cx + (px - widthPx / 2) / view.pxPerM, y: view.cy - (py - heightPx / 2) / view.pxPerM };
}

/** Zoom by `factor` keeping the metre under pixel (px, py) in place. */
export function zoomAt(view, widthPx, heightPx, px, py, factor) {
  const anchor = toMetres(view, widthPx, heightPx, px, py);
  const pxPerM = Math.min(Math.max(view.pxPerM * factor, 1e-3), 200);
  return {
    cx: anchor.x - (px - widthPx / 2) / pxPerM,
    cy: anchor.y + (py - heightPx / 2) / pxPerM,
    pxPerM,
  };
}

/** A scale bar about a quarter of `targetPx` long, in a round number of metres (1, 2 or 5 x 10^n). */
export function scaleBar(pxPerM, targetPx = 120) {
  const raw = targetPx / pxPerM;
  const power = 10 ** Math.floor(Math.log10(raw));
  const metres = [5, 2, 1].map((m) => m * power).find((m) => m <= raw) ?? power;
  return { metres, px: metres * pxPerM, label: metres >= 1000 ? `${metres / 1000} km` : `${metres} m` };
}

/** The outline and holes of a GeoJSON Polygon as rings of local metres. */
export function polygonRings(ref, geometry) {
  if (!geometry || geometry.type !== "Polygon") return [];
  return geometry.coordinates.map((ring) => ring.map(([lon, lat]) => project(ref, lat, lon)));
}

/** How many trail points the map keeps per badge (the positions the live stream brought). */
export const TRAIL_POINTS = 120;

/**
 * The fleet as the dashboard knows it: badges by DevEUI, zones, alerts newest first.
 * Live messages (docs/api.md, "Live stream") are applied with `apply`; the REST lists seed it.
 */
export class Fleet {
  constructor() {
    this.badges = new Map(); // dev_eui -> {dev_eui, name, position, trail: [{lat, lon, time}], battery_pct, last_uplink_at}
    this.geofences = [];
    this.alerts = []; // newest first (by id)
  }

  /** From `GET /api/v1/badges` items. */
  setBadges(items) {
    for (const item of items) {
      const badge = this._badge(item.dev_eui);
      badge.name = item.display_name || item.dev_eui;
      badge.wearer = item.wearer;
      badge.battery_pct = item.battery_pct;
      badge.last_uplink_at = item.last_uplink_at;
      if (item.position && isNewer(item.position, badge.position)) this._move(badge, item.position);
    }
  }

  setGeofences(items) { this.geofences = items; }

  /** From `GET /api/v1/alerts` items (any order). */
  setAlerts(items) {
    const byId = new Map(this.alerts.map((a) => [a.id, a]));
    for (const item of items) byId.set(item.id, item);
    this.alerts = [...byId.values()].sort((a, b) => b.id - a.id).slice(0, 200);
  }

  /** One live message, received at `receivedAt` (ISO time: a position shows the badge was just
   *  heard); returns what changed: "position", "alert" or null. */
  apply(message, receivedAt = null) {
    if (message.type === "position") {
      const badge = this._badge(message.badge);
      if (receivedAt) badge.last_uplink_at = receivedAt;
      if (!isNewer(message, badge.position)) return null;
      this._move(badge, message);
      return "position";
    }
    if (message.type === "alert") {
      const { alert_type: alertType, ...rest } = message;
      this.setAlerts([{ ...rest, type: alertType }]);
      return "alert";
    }
    return null;
  }

  /** Badges with an alarm nobody has acknowledged yet (``isAlarm``; a dangerous geofence
   *  crossing only until the same zone's all-clear): what the map marks red. */
  openAlarmBadges() {
    const open = new Set();
    const cleared = new Set(); // badge/zone pairs with a newer all-clear
    for (const alert of this.alerts) { // newest first
      const zone = alert.geofence == null ? null : `${alert.badge}/${alert.geofence}`;
      const alarm = alert.details ? alert.details.alarm : undefined;
      if (zone && alarm === false) { cleared.add(zone); continue; }
      if (!isAlarm(alert) || alert.acknowledged_at) continue;
      if (zone && cleared.has(zone)) continue;
      open.add(alert.badge);
    }
    return open;
  }

  /** The badge nearest to local metres (x, y) within `radiusM`, or null. */
  nearest(ref, x, y, radiusM) {
    let best = null, bestD = radiusM;
    for (const badge of this.badges.values()) {
      if (!badge.position) continue;
      const p = project(ref, badge.position.lat, badge.position.lon);
      const d = Math.hypot(p.x - x, p.y - y);
      if (d <= bestD) { best = badge; bestD = d; }
    }
    return best;
  }

  _badge(devEui) {
    let badge = this.badges.get(devEui);
    if (!badge) {
      badge = { dev_eui: devEui, name: devEui, position: null, trail: [], battery_pct: null, last_uplink_at: null };
      this.badges.set(devEui, badge);
    }
    return badge;
  }

  _move(badge, position) {
    badge.position = {
      time: position.time, lat: position.lat, lon: position.lon,
      accuracy_m: position.accuracy_m, heading_deg: position.heading_deg,
    };
    badge.trail.push({ time: position.time, lat: position.lat, lon: position.lon });
    if (badge.trail.length > TRAIL_POINTS) badge.trail.splice(0, badge.trail.length - TRAIL_POINTS);
  }
}

/** Someone may be in danger: a panic, a wearer still too long, a dangerous zone crossing. */
export function isAlarm(alert) {
  return alert.type === "panic" || alert.type === "no_motion" || (alert.details != null && alert.details.alarm === true);
}

function isNewer(position, current) {
  return !current || Date.parse(position.time) >= Date.parse(current.time);
}

/** "12 s", "4 min", "3 h" ago, for the badge list. */
export function age(isoTime, nowMs) {
  if (!isoTime) return "never";
  const s = Math.max(0, (nowMs - Date.parse(isoTime)) / 1000);
  if (s < 90) return `${Math.round(s)} s`;
  if (s < 5400) return `${Math.round(s / 60)} min`;
  return `${Math.round(s / 3600)} h`;
}
