// node --test: the dashboard's model and geometry (app/api/static/dashboard/map.js), run by
// tests/dashboard/test_dashboard.py. Expected figures come from independent formulas
// (haversine for distances) or from the API's documented message shapes.
import { test } from "node:test";
import assert from "node:assert/strict";
import {
  Fleet, TRAIL_POINTS, age, fitView, polygonRings, project, scaleBar, toMetres, toPixel, unproject, zoomAt,
} from "../../app/api/static/dashboard/map.js";

const REF = { lat: -27.6008, lon: -48.5194 };

function haversineM(a, b) {
  const r = 6371008.8, d = Math.PI / 180;
  const h = Math.sin(((b.lat - a.lat) * d) / 2) ** 2
    + Math.cos(a.lat * d) * Math.cos(b.lat * d) * Math.sin(((b.lon - a.lon) * d) / 2) ** 2;
  return 2 * r * Math.asin(Math.sqrt(h));
}

test("projection distances agree with haversine across a facility (< 10 cm per km: far below a pixel)", () => {
  for (const [dlat, dlon] of [[0.009, 0], [0, 0.01], [-0.006, 0.007], [0.0004, -0.0003]]) {
    const p = { lat: REF.lat + dlat, lon: REF.lon + dlon };
    const m = project(REF, p.lat, p.lon);
    const truth = haversineM(REF, p);
    assert.ok(Math.abs(Math.hypot(m.x, m.y) - truth) < 1e-4 * truth + 1e-6, `${truth}: ${Math.hypot(m.x, m.y)}`);
    const back = unproject(REF, m.x, m.y);
    assert.ok(Math.abs(back.lat - p.lat) < 1e-12 && Math.abs(back.lon - p.lon) < 1e-12);
  }
  const east = project(REF, REF.lat, REF.lon + 0.001);
  const north = project(REF, REF.lat + 0.001, REF.lon);
  assert.ok(east.x > 0 && Math.abs(east.y) < 1e-9 && north.y > 0 && Math.abs(north.x) < 1e-9);
});

test("fitView holds every point inside the padded canvas, and pixels round-trip", () => {
  const points = [{ x: -300, y: 20 }, { x: 500, y: -80 }, { x: 10, y: 260 }];
  const view = fitView(points, 800, 600, 40);
  for (const p of points) {
    const { px, py } = toPixel(view, 800, 600, p.x, p.y);
    assert.ok(px >= 40 - 1e-9 && px <= 760 + 1e-9 && py >= 40 - 1e-9 && py <= 560 + 1e-9, `${px},${py}`);
    const m = toMetres(view, 800, 600, px, py);
    assert.ok(Math.abs(m.x - p.x) < 1e-9 && Math.abs(m.y - p.y) < 1e-9);
  }
  const north = toPixel(view, 800, 600, 0, 100), south = toPixel(view, 800, 600, 0, -100);
  assert.ok(north.py < south.py, "north is up");
  assert.equal(fitView([], 800, 600).cx, 0);
});

test("zoomAt keeps the metre under the cursor in place", () => {
  const view = { cx: 10, cy: -5, pxPerM: 2 };
  const before = toMetres(view, 800, 600, 123, 456);
  const zoomed = zoomAt(view, 800, 600, 123, 456, 3);
  const after = toMetres(zoomed, 800, 600, 123, 456);
  assert.equal(zoomed.pxPerM, 6);
  assert.ok(Math.abs(before.x - after.x) < 1e-9 && Math.abs(before.y - after.y) < 1e-9);
});

test("scale bar is a round length near the target", () => {
  for (const pxPerM of [0.01, 0.37, 1, 2.5, 40]) {
    const bar = scaleBar(pxPerM, 120);
    const mantissa = bar.metres / 10 ** Math.floor(Math.log10(bar.metres));
    assert.ok([1, 2, 5].includes(Math.round(mantissa)), `${bar.metres}`);
    assert.ok(bar.px <= 120 + 1e-9 && bar.px > 120 / 2.5 - 1e-9, `${pxPerM}: ${bar.px}`);
  }
  assert.equal(scaleBar(0.01, 120).label, "10 km");
});

test("polygon rings: GeoJSON [lon, lat] order, holes kept, other geometries ignored", () => {
  const lonlat = (x, y) => { const g = unproject(REF, x, y); return [g.lon, g.lat]; };
  const square = (s) => [lonlat(-s, -s), lonlat(s, -s), lonlat(s, s), lonlat(-s, s), lonlat(-s, -s)];
  const rings = polygonRings(REF, { type: "Polygon", coordinates: [square(50), square(10)] });
  assert.equal(rings.length, 2);
  assert.ok(Math.abs(rings[0][2].x - 50) < 1e-6 && Math.abs(rings[0][2].y - 50) < 1e-6);
  assert.deepEqual(polygonRings(REF, { type: "Point", coordinates: [0, 0] }), []);
});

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

test("nearest badge within a radius", () => {
  const fleet = new Fleet();
  const a = unproject(REF, 100, 0), b = unproject(REF, 130, 0);
  fleet.apply(position("a1", "2026-12-12T08:00:00Z", a.lat, a.lon));
  fleet.apply(position("b2", "2026-12-12T08:00:00Z", b.lat, b.lon));
  assert.equal(fleet.nearest(REF, 104, 3, 10).dev_eui, "a1");
  assert.equal(fleet.nearest(REF, 127, 0, 10).dev_eui, "b2");
  assert.equal(fleet.nearest(REF, 115, 30, 10), null);
});

test("age", () => {
  const now = Date.parse("2026-12-12T08:00:00Z");
  assert.equal(age("2026-12-12T07:59:48Z", now), "12 s");
  assert.equal(age("2026-12-12T07:56:00Z", now), "4 min");
  assert.equal(age("2026-12-12T05:00:00Z", now), "3 h");
  assert.equal(age(null, now), "never");
});
