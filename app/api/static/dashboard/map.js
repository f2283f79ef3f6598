// The dashboard's model, free of the DOM and of Leaflet so that node can test it
// (tests/dashboard/map.test.mjs). dashboard.js draws it on a Leaflet map and wires it to the API.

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
    this.muster = null; // the evacuation on the board (`GET /evacuations/{id}` or a muster message)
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
   *  heard); returns what changed: "position", "alert", "muster" or null. */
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
    if (message.type === "muster") {
      if (this.muster && this.muster.id === message.id && this.muster.updated_at > message.updated_at) return null;
      this.muster = message;
      return "muster";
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

/** How each zone kind is drawn, and the word beside its colour (colour is never the only
 *  signal: the legend and each zone's label name the kind). */
export const ZONE_KINDS = {
  restricted: { label: "restricted", color: "#d62828", fillOpacity: 0.15, dashArray: null },
  permitted: { label: "permitted", color: "#2a9d58", fillOpacity: 0.0, dashArray: "8 5" },
  muster: { label: "muster point", color: "#0f766e", fillOpacity: 0.22, dashArray: "2 6" },
};

/** Leaflet path options of a zone. */
export function zoneStyle(kind) {
  const style = ZONE_KINDS[kind] || ZONE_KINDS.restricted;
  return { color: style.color, weight: 2, fillColor: style.color, fillOpacity: style.fillOpacity, dashArray: style.dashArray };
}

/** Leaflet rings (`[[{lat, lng}, ...], ...]`, outline then holes, open) to a GeoJSON Polygon with
 *  closed rings in `[lon, lat]` order, as the geofence API takes it. */
export function polygonFromRings(rings) {
  return {
    type: "Polygon",
    coordinates: rings.map((ring) => {
      const positions = ring.map((p) => [p.lng, p.lat]);
      const [first, last] = [positions[0], positions[positions.length - 1]];
      if (first[0] !== last[0] || first[1] !== last[1]) positions.push([...first]);
      return positions;
    }),
  };
}

/** The server's refusal as one line: FastAPI's 422 list (`[{loc, msg}]`) or a plain detail. */
export function describeRefusal(detail) {
  if (Array.isArray(detail)) {
    return detail.map((item) => {
      const where = (item.loc || []).filter((part) => part !== "body").join(".");
      return where ? `${where}: ${item.msg}` : item.msg;
    }).join("; ");
  }
  return String(detail);
}

/** The muster board's order: who may be in danger first (in danger, then unknown), the safe
 *  last; within a status the oldest news first, then by name. */
export const MUSTER_STATUSES = {
  in_danger: { rank: 0, icon: "⚠", label: "in danger" },
  unknown: { rank: 1, icon: "?", label: "unknown" },
  safe: { rank: 2, icon: "✔", label: "safe" },
};

export function musterOrder(badges) {
  const rank = (b) => (MUSTER_STATUSES[b.status] || MUSTER_STATUSES.unknown).rank;
  const age = (b) => (b.age_s == null ? Infinity : b.age_s);
  return [...badges].sort((a, b) => rank(a) - rank(b) || age(b) - age(a) || String(a.name || a.badge).localeCompare(String(b.name || b.badge)));
}

/** "4 min 05 s" since the start of an evacuation. */
export function elapsed(seconds) {
  const s = Math.max(0, Math.floor(seconds));
  const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), rest = s % 60;
  const pad = (n) => String(n).padStart(2, "0");
  return h ? `${h} h ${pad(m)} min` : `${m} min ${pad(rest)} s`;
}

/** The position along a track (`[{t_ms, lat, lon}]`, time order) at `tMs`: linear between the
 *  two points about it, held at the ends. The replay moves the badge with it. */
export function positionAt(points, tMs) {
  if (points.length === 0) return null;
  if (tMs <= points[0].t_ms) return { lat: points[0].lat, lon: points[0].lon, index: 0 };
  const last = points.length - 1;
  if (tMs >= points[last].t_ms) return { lat: points[last].lat, lon: points[last].lon, index: last };
  let lo = 0, hi = last; // points[lo].t_ms <= tMs < points[hi].t_ms
  while (hi - lo > 1) {
    const mid = (lo + hi) >> 1;
    if (points[mid].t_ms <= tMs) lo = mid; else hi = mid;
  }
  const a = points[lo], b = points[hi];
  const f = (tMs - a.t_ms) / (b.t_ms - a.t_ms);
  return { lat: a.lat + f * (b.lat - a.lat), lon: a.lon + f * (b.lon - a.lon), index: lo };
}

/** A GeoJSON track (`GET /badges/{dev_eui}/track`) as replay points. */
export function trackPoints(featureCollection) {
  return featureCollection.features
    .map((f) => ({ t_ms: Date.parse(f.properties.time), lon: f.geometry.coordinates[0], lat: f.geometry.coordinates[1] }))
    .filter((p) => Number.isFinite(p.t_ms))
    .sort((a, b) => a.t_ms - b.t_ms);
}

