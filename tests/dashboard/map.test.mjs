// node --test: the dashboard's model (app/api/static/dashboard/map.js), run by
// tests/dashboard/test_dashboard.py. Expected figures come from independent formulas or from
// the API's documented message shapes.
import { test } from "node:test";
import assert from "node:assert/strict";
import {
  Fleet, MUSTER_STATUSES, TRAIL_POINTS, ZONE_KINDS, age, describeRefusal, elapsed, musterOrder, polygonFromRings,
  positionAt, trackPoints, zoneStyle,
} from "../../app/api/static/dashboard/map.js";

function position(badge, time, lat, lon) {
  return { type: "position", badge, time, lat, lon, accuracy_m: 4.2, heading_deg: 90, facility_id: 1 };
}

test("live positions move badges; an older one (a late replay's echo) does not go back", () => {
  const fleet = new Fleet();
  fleet.setBadges([{ dev_eui: "a1", display_name: "Ana", battery_pct: 80, last_uplink_at: null,
                     position: { time: "2026-12-12T08:00:00Z", lat: 1, lon: 2, accuracy_m: 3, heading_deg: 0 } }]);
  assert.equal(fleet.apply(position("a1", "2026-12-12T08:00:30Z", 1.001, 2)), "position");
  assert.equal(fleet.apply(position("a1", "2026-12-12T07:59:00Z", 9, 9)), null);
  const badge = fleet.badges.get("a1");
  assert.equal(badge.name, "Ana");
  assert.equal(badge.position.lat, 1.001);
  assert.equal(badge.trail.length, 2);
  assert.equal(fleet.apply(position("b2", "2026-12-12T08:00:00Z", 3, 4), "2026-12-12T08:00:03Z"), "position");
  assert.equal(fleet.badges.get("b2").last_uplink_at, "2026-12-12T08:00:03Z"); // heard: shown as seen
  assert.equal(fleet.badges.get("b2").name, "b2");
  for (let i = 0; i < TRAIL_POINTS + 10; i++) {
    fleet.apply(position("a1", new Date(Date.parse("2026-12-12T09:00:00Z") + i * 1000).toISOString(), 1, 2));
  }
  assert.equal(badge.trail.length, TRAIL_POINTS);
  assert.equal(fleet.apply({ type: "pong", ping: 1 }), null);
});

function alert(id, type, badge, geofence, details, acknowledged_at = null) {
  return { type: "alert", alert_type: type, id, badge, geofence, facility_id: 1, time: "2026-12-12T08:00:00Z",
           created_at: "2026-12-12T08:00:01Z", details, acknowledged_at, acknowledged_by: null };
}

test("alerts: newest first, deduplicated by id; open alarms are unacknowledged and not cleared", () => {
  const fleet = new Fleet();
  fleet.apply(alert(1, "geofence_enter", "a1", 7, { alarm: true }));
  fleet.apply(alert(2, "geofence_enter", "b2", 7, { alarm: true }));
  fleet.apply(alert(3, "geofence_exit", "b2", 7, { alarm: false })); // b2 left the zone
  fleet.apply(alert(4, "panic", "c3", null, { lat: 1, lon: 2 }));
  fleet.apply(alert(5, "low_battery", "d4", null, { battery_pct: 12 }));
  fleet.apply(alert(6, "geofence_exit", "e5", 8, { alarm: true, kind: "permitted" })); // left the permitted area
  fleet.apply(alert(7, "no_motion", "f6", null, { still_s: 600 })); // man down?
  assert.deepEqual(fleet.alerts.map((a) => a.id), [7, 6, 5, 4, 3, 2, 1]);
  assert.equal(fleet.alerts[1].type, "geofence_exit");
  assert.deepEqual([...fleet.openAlarmBadges()].sort(), ["a1", "c3", "e5", "f6"]);
  fleet.setAlerts([{ ...fleet.alerts.find((a) => a.id === 4), acknowledged_at: "2026-12-12T08:01:00Z" }]);
  assert.deepEqual([...fleet.openAlarmBadges()].sort(), ["a1", "e5", "f6"]);
  assert.equal(fleet.alerts.length, 7);
});

test("age", () => {
  const now = Date.parse("2026-12-12T08:00:00Z");
  assert.equal(age("2026-12-12T07:59:48Z", now), "12 s");
  assert.equal(age("2026-12-12T07:56:00Z", now), "4 min");
  assert.equal(age("2026-12-12T05:00:00Z", now), "3 h");
  assert.equal(age(null, now), "never");
});

test("polygonFromRings: Leaflet's open rings become closed GeoJSON rings in [lon, lat] order", () => {
  const outline = [{ lat: 1, lng: 10 }, { lat: 1, lng: 11 }, { lat: 2, lng: 11 }];
  const hole = [{ lat: 1.2, lng: 10.5 }, { lat: 1.2, lng: 10.6 }, { lat: 1.3, lng: 10.6 }, { lat: 1.2, lng: 10.5 }];
  const polygon = polygonFromRings([outline, hole]);
  assert.equal(polygon.type, "Polygon");
  assert.deepEqual(polygon.coordinates[0], [[10, 1], [11, 1], [11, 2], [10, 1]]);
  assert.equal(polygon.coordinates[1].length, 4); // already closed: not closed twice
});

test("zone styles: each kind its colour and a word for it; an unknown kind drawn as restricted", () => {
  assert.deepEqual(Object.keys(ZONE_KINDS).sort(), ["muster", "permitted", "restricted"]);
  assert.notEqual(zoneStyle("muster").color, zoneStyle("restricted").color);
  assert.equal(zoneStyle("permitted").fillOpacity, 0);
  assert.deepEqual(zoneStyle("no-such-kind"), zoneStyle("restricted"));
  for (const kind of Object.values(ZONE_KINDS)) assert.ok(kind.label.length > 0);
});

test("describeRefusal: FastAPI's 422 list as one line, a plain detail as is", () => {
  assert.equal(describeRefusal([{ loc: ["body", "geometry"], msg: "ring 0 intersects itself" }, { loc: ["body"], msg: "x" }]),
    "geometry: ring 0 intersects itself; x");
  assert.equal(describeRefusal("geofence not found"), "geofence not found");
});

test("muster order: in danger, then unknown, then safe; the oldest news first within a status", () => {
  const board = musterOrder([
    { badge: "s1", status: "safe", age_s: 5 },
    { badge: "u1", status: "unknown", age_s: null },
    { badge: "d1", status: "in_danger", age_s: 10 },
    { badge: "d2", status: "in_danger", age_s: 300 },
    { badge: "u2", status: "unknown", age_s: 900 },
  ]);
  assert.deepEqual(board.map((b) => b.badge), ["d2", "d1", "u1", "u2", "s1"]);
  for (const status of Object.values(MUSTER_STATUSES)) assert.ok(status.icon && status.label); // never colour only
});

test("elapsed", () => {
  assert.equal(elapsed(65.9), "1 min 05 s");
  assert.equal(elapsed(3 * 3600 + 7 * 60), "3 h 07 min");
  assert.equal(elapsed(-3), "0 min 00 s");
});

test("replay: linear between the two points about an instant, held at the ends", () => {
  const points = trackPoints({ features: [
    { geometry: { coordinates: [10, 1] }, properties: { time: "2026-12-12T08:00:10Z" } },
    { geometry: { coordinates: [12, 3] }, properties: { time: "2026-12-12T08:00:20Z" } },
    { geometry: { coordinates: [0, 0] }, properties: { time: "2026-12-12T08:00:00Z" } }, // out of order
  ] });
  assert.deepEqual(points.map((p) => p.lon), [0, 10, 12]);
  const t0 = Date.parse("2026-12-12T08:00:00Z");
  assert.deepEqual(positionAt(points, t0 - 5000), { lat: 0, lon: 0, index: 0 });
  assert.deepEqual(positionAt(points, t0 + 15000), { lat: 2, lon: 11, index: 1 });
  assert.deepEqual(positionAt(points, t0 + 60000), { lat: 3, lon: 12, index: 2 });
  assert.equal(positionAt([], t0), null);
});

test("muster messages: the newest board wins", () => {
  const fleet = new Fleet();
  assert.equal(fleet.apply({ type: "muster", id: 3, updated_at: "2026-12-12T08:00:05Z", counts: { safe: 1 } }), "muster");
  assert.equal(fleet.apply({ type: "muster", id: 3, updated_at: "2026-12-12T08:00:01Z", counts: { safe: 0 } }), null);
  assert.equal(fleet.muster.counts.safe, 1);
});
