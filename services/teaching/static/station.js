// The teaching station's page: draws what the server steps, sends what the person does.
// The episode runs on the server at a steady rate; this page only holds the input
// (keyboard or gamepad) and shows the state, so a slow browser cannot change a demo.
"use strict";

const token = new URLSearchParams(location.search).get("token") || "";
const $ = (id) => document.getElementById(id);
const TLX = [
  ["mental", "Mental demand", "How mentally demanding was the task?"],
  ["physical", "Physical demand", "How physically demanding was the task?"],
  ["temporal", "Temporal demand", "How hurried or rushed was the pace?"],
  ["performance", "Performance", "How successful were you? (0 perfect, 20 failure)"],
  ["effort", "Effort", "How hard did you have to work?"],
  ["frustration", "Frustration", "How insecure, irritated or stressed were you?"],
];

const view = {
  task: null, guided: true, state: null, run: {}, history: null, budget: 0,
  notice: null, noticeUntil: 0, formShown: false, autoForm: false,
};
let socket = null;

// ------------------------------------------------------------------ the connection

function connect() {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  socket = new WebSocket(`${scheme}//${location.host}/ws?token=${encodeURIComponent(token)}`);
  socket.onopen = () => setConnection("connected", "up");
  socket.onclose = (event) => {
    setConnection(event.code === 4000 ? "opened in another tab" : "disconnected", "down");
    if (event.code !== 4000 && event.code !== 1008) setTimeout(connect, 1500);
  };
  socket.onmessage = (event) => receive(JSON.parse(event.data));
}

function send(message) {
  if (socket && socket.readyState === WebSocket.OPEN) socket.send(JSON.stringify(message));
}

function setConnection(text, cls) {
  const el = $("connection");
  el.textContent = text;
  el.className = `conn ${cls}`;
}

function receive(msg) {
  switch (msg.type) {
    case "hello":
      view.task = msg.task;
      view.guided = msg.guided;
      view.budget = msg.budget;
      view.run = msg.run || {};
      view.history = msg.history && msg.history.starts ? msg.history : null;
      $("station-id").textContent = msg.station_id;
      $("mode").textContent = msg.guided ? "guided: the agent picks the start" : "unguided: you pick the start";
      $("unguided-help").hidden = msg.guided;
      break;
    case "state":
      view.state = msg;
      break;
    case "run":
      view.run = msg;
      break;
    case "history":
      view.history = msg;
      break;
    case "notice":
      showNotice(msg.text);
      break;
    case "error":
      showNotice(msg.error);
      break;
    case "thanks":
      $("tlx-overlay").hidden = true;
      $("thanks-overlay").hidden = false;
      $("thanks-text").textContent =
        `Your session (${clock(msg.session_seconds)}) is stored with the run.`;
      break;
  }
  render();
}

function showNotice(text) {
  view.notice = text;
  view.noticeUntil = performance.now() + 4000;
}

// ------------------------------------------------------------------ input

const held = new Set();
const KEYS = {
  ArrowLeft: "left", KeyA: "left", ArrowRight: "right", KeyD: "right",
  ArrowUp: "up", KeyW: "up", ArrowDown: "down", KeyS: "down",
};
let shift = false;
let lastSent = "0,0";
let pad = { x: 0, y: 0, active: false, a: false };

function keyVector() {
  let x = (held.has("right") ? 1 : 0) - (held.has("left") ? 1 : 0);
  let y = (held.has("up") ? 1 : 0) - (held.has("down") ? 1 : 0);
  if (x !== 0 && y !== 0) { x *= Math.SQRT1_2; y *= Math.SQRT1_2; } // same speed every way
  const speed = shift ? 0.5 : 1;
  return [x * speed, y * speed];
}

function pushInput() {
  let [x, y] = keyVector();
  if (x === 0 && y === 0 && pad.active) [x, y] = [pad.x, pad.y];
  x = Math.round(x * 1000) / 1000;
  y = Math.round(y * 1000) / 1000;
  const key = `${x},${y}`;
  if (key !== lastSent) {
    lastSent = key;
    send({ type: "input", x, y });
  }
}

function typing(event) {
  return event.target && ["INPUT", "TEXTAREA", "SELECT"].includes(event.target.tagName);
}

window.addEventListener("keydown", (event) => {
  if (typing(event) || !$("tlx-overlay").hidden) return;
  shift = event.shiftKey;
  const dir = KEYS[event.code];
  if (dir) {
    event.preventDefault();
    held.add(dir);
  } else if (["Enter", "Space", "KeyR"].includes(event.code)) {
    event.preventDefault();
    if (view.state && view.state.phase === "failed") send({ type: "retry" });
  }
  pushInput();
});
window.addEventListener("keyup", (event) => {
  shift = event.shiftKey;
  const dir = KEYS[event.code];
  if (dir) held.delete(dir);
  pushInput();
});
window.addEventListener("blur", () => { held.clear(); pushInput(); }); // no stuck keys

// Gamepad API: poll on every frame (there are no axis events), first pad only.
function pollGamepad() {
  const pads = navigator.getGamepads ? Array.from(navigator.getGamepads()).filter(Boolean) : [];
  const gp = pads[0];
  if (gp) {
    const dead = (v) => (Math.abs(v) < 0.15 ? 0 : Math.max(-1, Math.min(1, v)));
    let x = dead(gp.axes[0] || 0);
    let y = -dead(gp.axes[1] || 0); // the API's y axis points down
    const b = (i) => gp.buttons[i] && gp.buttons[i].pressed;
    if (b(14)) x = -1; if (b(15)) x = 1; if (b(12)) y = 1; if (b(13)) y = -1; // d-pad
    pad = { x, y, active: true, a: pad.a };
    $("gamepad").textContent = `gamepad: ${gp.id}`;
    const a = !!b(0);
    if (a && !pad.a && view.state && view.state.phase === "failed") send({ type: "retry" });
    pad.a = a;
  } else if (pad.active) {
    pad = { x: 0, y: 0, active: false, a: false };
    $("gamepad").textContent = "no gamepad";
  }
  pushInput();
  requestAnimationFrame(pollGamepad);
}

// ------------------------------------------------------------------ the map

const map = $("map");
const MAP_PAD = 28; // room for the start ring at the map's edge
const ctx = map.getContext("2d");

function transform(canvas, size, pad) {
  const scale = Math.min((canvas.width - 2 * pad) / size[0], (canvas.height - 2 * pad) / size[1]);
  return {
    scale,
    x: (x) => pad + x * scale,
    y: (y) => canvas.height - pad - y * scale, // the map's y axis points up
    inv: (px, py) => [(px - pad) / scale, (canvas.height - pad - py) / scale],
  };
}

function drawWorld(c, t, task) {
  const [w, h] = task.size;
  c.fillStyle = "#fbfbf8";
  c.fillRect(t.x(0), t.y(h), w * t.scale, h * t.scale);
  c.strokeStyle = "#ecebe5";
  c.lineWidth = 1;
  for (let g = 1; g < Math.max(w, h); g += 1) {
    if (g < w) { c.beginPath(); c.moveTo(t.x(g), t.y(0)); c.lineTo(t.x(g), t.y(h)); c.stroke(); }
    if (g < h) { c.beginPath(); c.moveTo(t.x(0), t.y(g)); c.lineTo(t.x(w), t.y(g)); c.stroke(); }
  }
  c.strokeStyle = "#2b2e35";
  c.lineCap = "round";
  c.lineWidth = Math.max(2, t.scale * 0.22);
  c.strokeRect(t.x(0), t.y(h), w * t.scale, h * t.scale);
  for (const [a, b] of task.walls) {
    c.beginPath(); c.moveTo(t.x(a[0]), t.y(a[1])); c.lineTo(t.x(b[0]), t.y(b[1])); c.stroke();
  }
}

function disc(c, x, y, r, fill, stroke) {
  c.beginPath();
  c.arc(x, y, r, 0, 2 * Math.PI);
  if (fill) { c.fillStyle = fill; c.fill(); }
  if (stroke) { c.strokeStyle = stroke; c.stroke(); }
}

function drawMap() {
  const task = view.task;
  ctx.clearRect(0, 0, map.width, map.height);
  if (!task) return;
  const t = transform(map, task.size, MAP_PAD);
  drawWorld(ctx, t, task);
  const s = view.state;
  // The region the task's starts come from, faint, so the person knows the game.
  const sr = task.start;
  ctx.strokeStyle = "rgba(47, 111, 219, 0.25)";
  ctx.lineWidth = Math.max(3, t.scale * 0.25);
  if (sr.y[0] === sr.y[1]) {
    ctx.beginPath(); ctx.moveTo(t.x(sr.x[0]), t.y(sr.y[0])); ctx.lineTo(t.x(sr.x[1]), t.y(sr.y[0])); ctx.stroke();
  } else {
    ctx.strokeRect(t.x(sr.x[0]), t.y(sr.y[1]), (sr.x[1] - sr.x[0]) * t.scale, (sr.y[1] - sr.y[0]) * t.scale);
  }
  const goal = s && s.goal ? s.goal : [task.goal.x[0], task.goal.y[0]];
  disc(ctx, t.x(goal[0]), t.y(goal[1]), task.goal_radius * t.scale, "rgba(63, 157, 74, 0.22)", null);
  ctx.lineWidth = 2;
  disc(ctx, t.x(goal[0]), t.y(goal[1]), task.goal_radius * t.scale, null, "#3f9d4a");
  ctx.fillStyle = "#2d7a36";
  ctx.font = `600 ${Math.round(t.scale * 0.6)}px system-ui, sans-serif`;
  ctx.textAlign = "center";
  ctx.fillText("goal", t.x(goal[0]), t.y(goal[1] + task.goal_radius + 0.35));
  if (!s) return;
  if (s.start) {
    // The queried start, highlighted: a ring that breathes while it waits for the person.
    const pulse = s.phase === "ready" ? 0.15 * Math.sin(performance.now() / 250) : 0;
    ctx.lineWidth = 3;
    disc(ctx, t.x(s.start[0]), t.y(s.start[1]), (0.75 + pulse) * t.scale, "rgba(242, 178, 51, 0.25)", "#f2b233");
  }
  if (s.trail && s.trail.length > 1) {
    ctx.strokeStyle = s.phase === "failed" ? "rgba(194, 87, 26, 0.8)" : "rgba(47, 111, 219, 0.7)";
    ctx.lineWidth = Math.max(2, t.scale * 0.12);
    ctx.lineJoin = "round";
    ctx.beginPath();
    s.trail.forEach(([x, y], i) => (i ? ctx.lineTo(t.x(x), t.y(y)) : ctx.moveTo(t.x(x), t.y(y))));
    ctx.stroke();
  }
  if (s.position) {
    const colour = s.phase === "failed" ? "#c2571a" : s.phase === "accepted" ? "#2e8540" : "#2f6fdb";
    ctx.lineWidth = 2;
    disc(ctx, t.x(s.position[0]), t.y(s.position[1]), 0.35 * t.scale, colour, "white");
  }
}

// ------------------------------------------------------------------ the history picture

const hist = $("history");
const hctx = hist.getContext("2d");
const RAMP = [[59, 91, 219], [63, 166, 160], [242, 178, 51], [232, 89, 12], [201, 42, 42]];

function rampColour(f) {
  const p = Math.max(0, Math.min(1, f)) * (RAMP.length - 1);
  const i = Math.min(RAMP.length - 2, Math.floor(p));
  const u = p - i;
  const c = RAMP[i].map((v, k) => Math.round(v + u * (RAMP[i + 1][k] - v)));
  return `rgb(${c[0]}, ${c[1]}, ${c[2]})`;
}

function drawHistory() {
  const task = view.task;
  hctx.clearRect(0, 0, hist.width, hist.height);
  if (!task) return;
  const t = transform(hist, task.size, 8);
  drawWorld(hctx, t, task);
  const h = view.history;
  if (!h || !h.starts || h.starts.length === 0) {
    $("history-detail").textContent = "no episodes yet";
    return;
  }
  const us = h.uncertainties;
  // Colour by rank, not value: a few huge TD errors would leave everything else blue.
  const order = us.map((u, i) => [u, i]).sort((a, b) => a[0] - b[0]);
  const rank = new Array(us.length);
  order.forEach(([, i], r) => (rank[i] = us.length > 1 ? r / (us.length - 1) : 0.5));
  h.starts.forEach(([x, y], i) => {
    const f = rank[i];
    const above = h.threshold !== null && us[i] > h.threshold;
    hctx.lineWidth = above ? 2 : 1;
    disc(hctx, t.x(x), t.y(y), (above ? 0.55 : 0.4) * t.scale, rampColour(f), above ? "#22252b" : "white");
  });
  const thr = h.threshold === null ? "filling up" : `threshold ${h.threshold.toFixed(1)}`;
  $("history-detail").textContent =
    `last ${h.starts.length} episodes · ${thr} · ${h.answered} answered, ${h.pending} pending`;
}

// ------------------------------------------------------------------ the panel

function clock(seconds) {
  const s = Math.max(0, Math.round(seconds || 0));
  return `${Math.floor(s / 60)}:${String(s % 60).padStart(2, "0")}`;
}

const STATUS = {
  idle: () => "Waiting for the agent to ask for a demo…",
  choosing: () => "Click a start on the map, then drive to the green goal.",
  ready: () => "Drive to the green goal: arrow keys / WASD or a gamepad. The clock is running.",
  driving: (s) => `Driving… step ${s.step} of ${s.max_steps}.`,
  failed: (s) => (s.outcome === "timeout" ? "Out of steps." : "Hit a wall.") +
    " Press Enter (gamepad A) or Retry to start again from the same place.",
  accepted: (s) => `Goal reached in ${s.step} steps! Sending the demo…`,
};

function render() {
  const s = view.state;
  drawMap();
  drawHistory();
  const status = $("status");
  if (s) {
    map.dataset.phase = s.phase;
    map.dataset.step = s.step;
    map.dataset.x = s.position ? s.position[0] : "";
    map.dataset.y = s.position ? s.position[1] : "";
    map.dataset.queryId = s.query_id || "";
    map.className = s.phase === "choosing" ? "choosing" : "";
    let text = s.session_over ? "Session over. Thank you for teaching!" : STATUS[s.phase](s);
    if (view.notice && performance.now() < view.noticeUntil && s.phase === "idle") text = view.notice;
    status.textContent = text;
    status.dataset.phase = s.phase;
    status.className = `status ${s.phase}`;
    const req = $("request");
    req.dataset.queryId = s.query_id || "";
    req.dataset.attempt = s.attempt || "";
    req.classList.toggle("active", !!s.query_id);
    if (s.query_id) {
      $("request-id").textContent = s.query_id;
      const start = s.feature ? `(${s.feature[0].toFixed(1)}, ${s.feature[1].toFixed(1)})` : "";
      $("request-detail").textContent = view.guided
        ? `from ${start} · attempt ${s.attempt} · ${clock(s.seconds)}`
        : `pick your own start · attempt ${s.attempt} · ${clock(s.seconds)}`;
    } else {
      $("request-id").textContent = s.queued ? `${s.queued} waiting` : "none";
      $("request-detail").textContent = "The agent asks when it is unsure.";
    }
    $("demos").textContent = `${s.demos_given} / ${s.budget}`;
    $("time").textContent = clock(s.human_seconds);
    $("retries").textContent = `retries: ${s.retries}`;
    $("retry").disabled = s.phase !== "failed";
  }
  const run = view.run || {};
  if (run.total_steps) {
    const pct = Math.round((100 * run.env_step) / run.total_steps);
    $("run-demos").textContent = `run: ${run.demos_used} of ${run.budget} demos · ${pct}% trained`;
  }
  if (s && s.session_over && $("tlx-overlay").hidden && $("thanks-overlay").hidden) {
    $("thanks-overlay").hidden = false; // e.g. a reload after the form was sent
  }
  // The session ends by itself when there is nothing left to teach.
  const spent = view.history && view.history.budget && view.history.answered >= view.history.budget;
  if (s && !s.session_over && !view.autoForm && (run.training_done || spent) && !s.query_id) {
    view.autoForm = true;
    openForm(run.training_done ? "Training is over." : "The run has all the demos it may ask for.");
  }
}

function tick() {
  drawMap(); // the pulsing start ring
  requestAnimationFrame(tick);
}

// ------------------------------------------------------------------ the NASA-TLX form

function buildForm() {
  const box = $("tlx-scales");
  for (const [name, label, hint] of TLX) {
    const row = document.createElement("div");
    row.className = "scale";
    row.innerHTML =
      `<label for="tlx-${name}">${label}</label>` +
      `<input type="range" id="tlx-${name}" name="${name}" min="0" max="20" step="1" value="10" data-testid="tlx-${name}">` +
      `<output id="tlx-${name}-value">10</output><span class="hint">${hint}</span>`;
    box.appendChild(row);
    const input = row.querySelector("input");
    input.addEventListener("input", () => ($(`tlx-${name}-value`).textContent = input.value));
  }
  $("tlx").addEventListener("submit", (event) => {
    event.preventDefault();
    const message = { type: "tlx" };
    for (const [name] of TLX) message[name] = parseInt($(`tlx-${name}`).value, 10);
    send(message);
  });
  $("tlx-cancel").addEventListener("click", () => ($("tlx-overlay").hidden = true));
  $("end").addEventListener("click", () => openForm("Ending the session."));
  $("retry").addEventListener("click", () => send({ type: "retry" }));
  $("new-session").addEventListener("click", () => {
    $("thanks-overlay").hidden = true;
    view.autoForm = false;
    if (view.state) view.state.session_over = false; // until the server's next state says so
    send({ type: "new_session" });
  });
}

function openForm(why) {
  held.clear();
  pushInput();
  $("tlx-why").textContent =
    `${why} NASA-TLX: rate each from 0 (very low) to 20 (very high); for performance 0 is perfect.`;
  $("tlx-overlay").hidden = false;
}

map.addEventListener("click", (event) => {
  if (view.guided || !view.task || !view.state || !view.state.query_id) return;
  const rect = map.getBoundingClientRect();
  const px = ((event.clientX - rect.left) * map.width) / rect.width;
  const py = ((event.clientY - rect.top) * map.height) / rect.height;
  const [x, y] = transform(map, view.task.size, MAP_PAD).inv(px, py);
  send({ type: "start", x, y });
});

buildForm();
connect();
requestAnimationFrame(pollGamepad);
requestAnimationFrame(tick);
