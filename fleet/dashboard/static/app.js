// cellfleet dashboard: the camera picture with the fleet drawn on it, in image pixels.
// One WebSocket to the dashboard server (fleet/dashboard/server.py): JSON messages
// (hello, state, result) and binary camera frames (JPEG), each acked once drawn.
"use strict";

const COLORS = {
  tracking: "#4fc36b", avoiding: "#f0a030", holding: "#66b2ff", stopped: "#e05050",
  blocked: "#d060d0", lost: "#999999", idle: "#999999", error: "#ff3030",
};
const TRAIL = 150; // positions kept per robot (state messages arrive at 10 Hz)

const canvas = document.getElementById("picture");
const ctx = canvas.getContext("2d");
const app = {
  role: null, site: "", dMin: 0, dMax: 0, state: null, picture: null,
  framesDrawn: 0, trails: new Map(), selected: new Set(), tool: null,
  drawing: [], circle: null, req: 0, results: [],
};
window.cellfleet = app; // for people poking at it in the console, and for the tests

let ws = null;

function connect() {
  ws = new WebSocket(`ws://${location.host}/ws`);
  ws.binaryType = "blob";
  ws.onopen = () => badge("link", "connected", "ok");
  ws.onclose = () => { badge("link", "disconnected — retrying", "bad"); setTimeout(connect, 1000); };
  ws.onmessage = (ev) => (typeof ev.data === "string" ? onText(ev.data) : onFrame(ev.data));
}

function badge(id, text, cls) {
  const el = document.getElementById(id);
  el.textContent = text;
  el.className = "badge " + (cls || "");
}

function send(obj) {
  if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(obj));
}

async function onFrame(blob) {
  try {
    const bmp = await createImageBitmap(blob);
    if (app.picture) app.picture.close();
    app.picture = bmp;
    if (canvas.width !== bmp.width || canvas.height !== bmp.height) {
      canvas.width = bmp.width;
      canvas.height = bmp.height;
    }
    app.framesDrawn += 1;
    draw();
  } catch (e) {
    app.badFrames = (app.badFrames || 0) + 1; // a corrupt frame: skip it, ask for the next
  } finally {
    send({ type: "ack" });
  }
}

function onText(text) {
  const msg = JSON.parse(text);
  if (msg.type === "hello") {
    app.role = msg.role; app.site = msg.site; app.dMin = msg.d_min; app.dMax = msg.d_max;
    document.body.classList.toggle("observer", msg.role !== "operator");
    document.getElementById("site").textContent = `site ${msg.site}`;
    badge("role", msg.role === "operator" ? "operator" : "observer: read-only", "");
  } else if (msg.type === "state") {
    onState(msg);
  } else if (msg.type === "result") {
    onResult(msg);
  }
}

function onState(st) {
  app.state = st;
  if (st.camera && !app.picture && (canvas.width !== st.camera.width || canvas.height !== st.camera.height)) {
    canvas.width = st.camera.width;
    canvas.height = st.camera.height;
  }
  for (const r of st.robots) {
    if (r.x == null) continue;
    const trail = app.trails.get(r.rid) || [];
    const last = trail[trail.length - 1];
    if (!last || Math.hypot(last[0] - r.x, last[1] - r.y) > 0.5) trail.push([r.x, r.y]);
    if (trail.length > TRAIL) trail.shift();
    app.trails.set(r.rid, trail);
  }
  const f = st.frames;
  document.getElementById("rates").textContent =
    `frames: ${app.framesDrawn} drawn here, ${f.dropped} skipped by browsers slower than the camera`;
  renderFleet(st.robots);
  renderMissions(st.missions);
  draw();
}

// ------------------------------------------------------------------------------ drawing

function draw() {
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (app.picture) ctx.drawImage(app.picture, 0, 0);
  const st = app.state;
  if (!st) return;
  const px = Math.max(1, canvas.width / 640); // line widths that stay visible when scaled
  for (const o of st.obstacles) {
    ring(o.x, o.y, o.r, "rgba(255,80,80,0.35)", "#ff5050", px * 2);
    ring(o.x, o.y, o.r + app.dMin, null, "rgba(255,120,120,0.8)", px, [4 * px, 4 * px]);
    ring(o.x, o.y, o.r + app.dMax, null, "rgba(255,200,120,0.6)", px, [2 * px, 6 * px]);
    label(o.oid, o.x, o.y, "#fff", px);
  }
  for (const [rid, path] of Object.entries(st.paths)) {
    polyline(path, "rgba(120,200,255,0.75)", px * 1.5, [6 * px, 5 * px]);
  }
  for (const [rid, trail] of app.trails) polyline(trail, "rgba(255,255,255,0.45)", px, []);
  for (const r of st.robots) {
    if (r.x == null) continue;
    const color = COLORS[r.mode] || "#ccc";
    const size = Math.max(8, r.size || 12);
    if (r.x_d != null) {
      line(r.x, r.y, r.x_d, r.y_d, "rgba(120,200,255,0.9)", px);
      cross(r.x_d, r.y_d, 5 * px, "#78c8ff", px * 1.5);
    }
    ring(r.x, r.y, size * 0.75, color + "55", color, px * 2);
    if (app.selected.has(r.rid)) ring(r.x, r.y, size * 1.2, null, "#ffffff", px * 2, [3 * px, 3 * px]);
    if (r.phi != null) { // phi counter-clockwise as the picture is seen, y down
      line(r.x, r.y, r.x + Math.cos(r.phi) * size * 1.4, r.y - Math.sin(r.phi) * size * 1.4, color, px * 2.5);
    }
    label(String(r.rid), r.x + size, r.y - size, color, px);
  }
  if (app.drawing.length) {
    polyline(app.drawing, "#ffe040", px * 2, []);
    for (const p of app.drawing) cross(p[0], p[1], 4 * px, "#ffe040", px);
  }
  if (app.circle) ring(app.circle.cx, app.circle.cy, app.circle.r, null, "#ffe040", px * 2, []);
}

function ring(x, y, r, fill, stroke, width, dash) {
  ctx.beginPath();
  ctx.arc(x, y, Math.max(r, 0.5), 0, 2 * Math.PI);
  if (fill) { ctx.fillStyle = fill; ctx.fill(); }
  ctx.setLineDash(dash || []);
  ctx.strokeStyle = stroke; ctx.lineWidth = width; ctx.stroke();
  ctx.setLineDash([]);
}

function polyline(pts, stroke, width, dash) {
  if (!pts || pts.length < 2) return;
  ctx.beginPath();
  ctx.moveTo(pts[0][0], pts[0][1]);
  for (const p of pts) ctx.lineTo(p[0], p[1]);
  ctx.setLineDash(dash || []);
  ctx.strokeStyle = stroke; ctx.lineWidth = width; ctx.stroke();
  ctx.setLineDash([]);
}

function line(x0, y0, x1, y1, stroke, width) { polyline([[x0, y0], [x1, y1]], stroke, width, []); }

function cross(x, y, s, stroke, width) {
  line(x - s, y, x + s, y, stroke, width);
  line(x, y - s, x, y + s, stroke, width);
}

function label(text, x, y, color, px) {
  ctx.font = `bold ${Math.round(12 * px)}px system-ui, sans-serif`;
  ctx.lineWidth = 3 * px; ctx.strokeStyle = "rgba(0,0,0,0.8)"; ctx.strokeText(text, x, y);
  ctx.fillStyle = color; ctx.fillText(text, x, y);
}

// ------------------------------------------------------------------------------- tables

const fmt = (v, d = 1) => (v == null ? "–" : Number(v).toFixed(d));

function renderFleet(robots) {
  const body = document.querySelector("#fleet tbody");
  body.replaceChildren(...robots.map((r) => {
    const tr = document.createElement("tr");
    tr.dataset.rid = r.rid;
    tr.className = app.selected.has(r.rid) ? "selected" : "";
    const cells = [null, String(r.rid), r.mode || "–", r.mission || "–", fmt(r.err), fmt(r.jv, 1),
      fmt(r.jw, 2), fmt(r.pose_age_ms, 0), r.link];
    cells.forEach((text, i) => {
      const td = document.createElement("td");
      if (i === 0) {
        const box = document.createElement("input");
        box.type = "checkbox"; box.className = "select operator"; box.dataset.rid = r.rid;
        box.checked = app.selected.has(r.rid);
        box.onchange = () => toggle(r.rid);
        td.appendChild(box);
      } else {
        td.textContent = text;
      }
      if (i === 2) td.className = "mode " + (r.mode || "");
      tr.appendChild(td);
    });
    if (r.detail) tr.title = r.detail;
    return tr;
  }));
}

function renderMissions(missions) {
  const body = document.querySelector("#missions tbody");
  body.replaceChildren(...missions.map((m) => {
    const tr = document.createElement("tr");
    tr.dataset.mid = m.id;
    const detail = m.errors.length ? m.errors.map((e) => `${e.field}: ${e.detail}`).join("; ") : m.detail;
    for (const [text, cls] of [[m.id, ""], [m.status, "status"], [m.robots.join(","), ""], [detail, "detail"]]) {
      const td = document.createElement("td");
      td.textContent = text; td.className = cls;
      tr.appendChild(td);
    }
    const td = document.createElement("td");
    if (m.status === "queued" || m.status === "underway") {
      const b = document.createElement("button");
      b.textContent = "cancel"; b.className = "cancel operator";
      b.onclick = () => send({ type: "cancel", req: ++app.req, id: m.id });
      td.appendChild(b);
    }
    tr.appendChild(td);
    return tr;
  }));
}

// ------------------------------------------------------------------------------ actions

function toggle(rid) {
  if (app.selected.has(rid)) app.selected.delete(rid); else app.selected.add(rid);
  const ids = [...app.selected].sort((a, b) => a - b);
  document.getElementById("selection").textContent =
    ids.length ? `robots ${ids.join(", ")} selected` : "no robot selected (click one on the picture or in the table)";
  if (app.state) renderFleet(app.state.robots);
  updateSend();
  draw();
}

function setTool(tool) {
  app.tool = app.tool === tool ? null : tool;
  app.drawing = []; app.circle = null;
  for (const b of document.querySelectorAll("#tools [data-tool]")) b.classList.toggle("on", b.dataset.tool === app.tool);
  updateSend();
  draw();
}

function updateSend() {
  const shape = (app.tool === "waypoints" && app.drawing.length >= 2) || (app.tool === "circle" && app.circle && app.circle.r > 2);
  document.getElementById("send").disabled = !(shape && app.selected.size);
}

function imagePoint(ev) { // the picture's pixels, wherever the mouse is (off it too)
  const box = canvas.getBoundingClientRect();
  return [
    Math.round(((ev.clientX - box.left) / box.width) * canvas.width * 10) / 10,
    Math.round(((ev.clientY - box.top) / box.height) * canvas.height * 10) / 10,
  ];
}

function robotAt(p) {
  if (!app.state) return null;
  let best = null, bestD = Infinity;
  for (const r of app.state.robots) {
    if (r.x == null) continue;
    const d = Math.hypot(r.x - p[0], r.y - p[1]);
    if (d < Math.max(14, (r.size || 12) * 1.2) && d < bestD) { best = r; bestD = d; }
  }
  return best;
}

canvas.addEventListener("mousedown", (ev) => {
  const p = imagePoint(ev);
  if (app.tool === "circle") { app.circle = { cx: p[0], cy: p[1], r: 0 }; draw(); return; }
  if (app.tool === "waypoints") { app.drawing.push(p); updateSend(); draw(); return; }
  const r = robotAt(p);
  if (r && app.role === "operator") toggle(r.rid);
});

window.addEventListener("mousemove", (ev) => {
  if (app.tool !== "circle" || !app.circle || app.circle.done || !(ev.buttons & 1)) return;
  const p = imagePoint(ev);
  app.circle.r = Math.round(Math.hypot(p[0] - app.circle.cx, p[1] - app.circle.cy) * 10) / 10;
  draw();
});

window.addEventListener("mouseup", () => {
  if (app.tool === "circle" && app.circle) { app.circle.done = true; updateSend(); }
});

function missionOf() {
  const robots = [...app.selected].sort((a, b) => a - b);
  const speed = Number(document.getElementById("speed").value) || 20;
  let leader;
  if (app.tool === "waypoints") {
    leader = { kind: "waypoints", points: app.drawing, speed };
  } else {
    const c = app.circle;
    leader = { kind: "circle", center: [c.cx, c.cy], radius: c.r, omega: speed / c.r };
  }
  const id = `dash-${Date.now().toString(36)}`;
  // One robot follows the drawing; several follow it in a convoy, one behind the other.
  return robots.length === 1
    ? { id, robots, trajectory: leader }
    : { id, robots, convoy: { leader, gap_px: 40 } };
}

document.getElementById("send").onclick = () => {
  send({ type: "submit", req: ++app.req, mission: missionOf() });
  setTool(app.tool);
};
document.getElementById("clear").onclick = () => { app.drawing = []; app.circle = null; updateSend(); draw(); };
for (const b of document.querySelectorAll("#tools [data-tool]")) b.onclick = () => setTool(b.dataset.tool);
document.getElementById("stop-all").onclick = () => send({ type: "stop", req: ++app.req, reason: "stop-all button" });

function onResult(msg) {
  app.results.push(msg);
  const box = document.getElementById("messages");
  const div = document.createElement("div");
  if (msg.ok) {
    const what = msg.action === "submit" ? `mission ${msg.state.id}: ${msg.state.status}`
      : msg.action === "cancel" ? `cancel of ${msg.id} sent` : "stop-all sent: every robot commanded to stop";
    div.textContent = what;
  } else {
    const errs = msg.errors || (msg.state && msg.state.errors) || [];
    const head = msg.state ? `mission ${msg.state.id} rejected` : "refused";
    div.textContent = `${head}: ` + errs.map((e) => `${e.field}: ${e.detail}`).join("; ");
    div.className = "error";
  }
  box.prepend(div);
  while (box.children.length > 6) box.lastChild.remove();
}

connect();
