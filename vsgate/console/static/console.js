// The vsgate console page: live view over the WebSocket, control, programs, recordings.
"use strict";
const $ = id => document.getElementById(id);
const params = new URLSearchParams(location.search);
const token = params.get("token") || sessionStorage.getItem("vsgate-token") || "";
if (token) sessionStorage.setItem("vsgate-token", token);
const WINDOW_S = 10;  // seconds of history in the scrolling plots
const C = window.vsgateConsole = { frames: 0, states: 0, last: null, robot: null, info: null, plan: null,
  answers: [], planAnswers: 0, frameTimes: [] };

async function api(path, body) {
  const opts = { headers: { "X-Console-Token": token } };
  if (body !== undefined) { opts.method = "POST"; opts.body = JSON.stringify(body); opts.headers["Content-Type"] = "application/json"; }
  const r = await fetch(path, opts);
  let data; try { data = await r.json(); } catch (e) { data = { ok: false, error: { code: "http_" + r.status, message: r.statusText } }; }
  return data;
}
const fmt = (v, d = 4) => (v === null || v === undefined || Number.isNaN(v)) ? "–" : Number(v).toFixed(d);
const esc = s => String(s).replace(/[&<>"]/g, c => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c]));

// ------------------------------------------------------------------ plots
const plots = { pos: [], ferr: null, data: { t: [], q: [], target: [], ferr: [] }, dof: 0 };
function makePlots(dof) {
  $("plots").innerHTML = ""; plots.pos = []; plots.dof = dof;
  plots.data = { t: [], q: [...Array(dof)].map(() => []), target: [...Array(dof)].map(() => []), ferr: [...Array(dof)].map(() => []) };
  const colours = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"];
  for (let j = 0; j < dof; j++) {
    const el = document.createElement("div"); el.className = "plot"; el.id = "plot-joint-" + j; $("plots").appendChild(el);
    plots.pos.push(new uPlot({ title: "joint " + (j + 1) + ": actual vs target (rad)", width: 380, height: 150,
      scales: { x: { time: false } }, legend: { show: false },
      series: [{}, { label: "actual", stroke: "#1f77b4", width: 1.5 }, { label: "target", stroke: "#ff7f0e", width: 1, dash: [4, 3] }] },
      [[], [], []], el));
  }
  const el = document.createElement("div"); el.className = "plot"; el.id = "plot-following"; $("plots").appendChild(el);
  plots.ferr = new uPlot({ title: "following error (mrad)", width: 380, height: 150, scales: { x: { time: false } },
    legend: { show: false }, series: [{}, ...[...Array(dof)].map((_, j) => ({ label: "j" + (j + 1), stroke: colours[j % 6], width: 1 }))] },
    [[], ...[...Array(dof)].map(() => [])], el);
}
function pushState(s) {
  const d = plots.data, servo = s.servo || {};
  if (!s.q) return;
  if (plots.dof !== s.q.length) makePlots(s.q.length);
  d.t.push(s.t);
  for (let j = 0; j < plots.dof; j++) {
    d.q[j].push(s.q[j]);
    d.target[j].push(servo.target ? servo.target[j] : null);
    const fe = servo.following_error ? servo.following_error[j] : null;
    d.ferr[j].push(fe === null || fe === undefined ? null : fe * 1e3);
  }
  const t0 = s.t - WINDOW_S; let cut = 0;
  while (cut < d.t.length && d.t[cut] < t0) cut++;
  if (cut) { d.t.splice(0, cut); for (const k of ["q", "target", "ferr"]) d[k].forEach(a => a.splice(0, cut)); }
}
function redrawPlots() {
  const d = plots.data; if (!d.t.length) return;
  const rel = d.t.map(t => t - d.t[d.t.length - 1]);
  plots.pos.forEach((p, j) => p.setData([rel, d.q[j], d.target[j]]));
  if (plots.ferr) plots.ferr.setData([rel, ...d.ferr]);
  C.plotPoints = rel.length;
}

// ------------------------------------------------------------------ live view
const view3d = new View3D($("view3d"));
let trail = [], lastEventSeen = 0;
function showState(s) {
  C.last = s; const servo = s.servo || {};
  $("status").textContent = s.status || "–"; $("status-message").textContent = s.status_message || "";
  $("loop-state").textContent = s.loop || "–";
  $("override-now").textContent = s.override === null || s.override === undefined ? "–" : Math.round(s.override * 100) + " %";
  const e = s.execution;
  $("progress-bar").style.width = e ? (100 * e.progress).toFixed(1) + "%" : "0";
  $("progress-text").textContent = e ? `${(100 * e.progress).toFixed(1)} % of ${fmt(e.duration, 2)} s (${e.execution_id})` : "idle";
  $("lateness").textContent = servo.lateness === null || servo.lateness === undefined ? "–" : fmt(servo.lateness * 1e3, 3) + " ms";
  $("overruns").textContent = servo.overruns !== undefined ? `${servo.overruns} in ${servo.cycles} cycles of this motion` : "–";
  $("bus-load").textContent = servo.bus_load !== undefined ? `${(servo.bus_load * 100).toFixed(1)} % worst case (limit ${(servo.max_bus_load * 100).toFixed(0)} %)` : "–";
  const cause = s.cause;
  $("cause").classList.toggle("hidden", !cause);
  if (cause) $("cause").innerHTML = `<b>fault</b> node ${esc(cause.node ?? "–")}, ${esc(cause.kind)}: ${esc(cause.message)}`;
  const drives = s.drives || [];
  $("drives").tBodies[0].innerHTML = drives.map((d, i) =>
    `<tr><td>${d.node_id}</td><td id="drive-state-${i}">${esc(d.state)}</td><td id="drive-nmt-${i}">${esc(servo.nmt ? servo.nmt[i] ?? "–" : "–")}</td></tr>`).join("");
  const q = s.q || [];
  $("joints").tBodies[0].innerHTML = q.map((v, j) =>
    `<tr><td>${j + 1}</td><td id="q-${j}">${fmt(v, 5)}</td><td id="target-${j}">${servo.target ? fmt(servo.target[j], 5) : "–"}</td>` +
    `<td id="ferr-${j}">${servo.following_error && servo.following_error[j] !== null ? fmt(servo.following_error[j] * 1e3, 4) : "–"}</td></tr>`).join("");
}
function showEvents(events) {
  const ol = $("events");
  for (const ev of events) {
    const li = document.createElement("li"); li.className = ev.event;
    const extra = ev.event === "fault" ? ` node ${ev.node ?? "–"} ${ev.kind || ""}: ${ev.message || ""}` :
      ev.mode ? ` (${ev.mode})` : ev.statistics ? ` overruns ${ev.statistics.overruns}` : "";
    li.textContent = `${new Date((ev.received || 0) * 1000).toLocaleTimeString()} ${ev.event} ${ev.execution_id || ""}${extra}`;
    ol.insertBefore(li, ol.firstChild);
  }
  C.events = (C.events || 0) + events.length;
}
// drawing is paced by the browser (one redraw per animation frame at most, only with new data), so a busy
// renderer drops redraws, never input events or WebSocket frames
let drawPending = false;
function scheduleDraw() {
  if (drawPending) return;
  drawPending = true;
  requestAnimationFrame(() => {
    drawPending = false; C.draws = (C.draws || 0) + 1;
    showState(C.last); redrawPlots(); view3d.setTrail(trail); view3d.draw();
  });
}
let ws = null;
function connect(robot) {
  if (ws) { ws.onclose = null; ws.close(); }
  C.robot = robot; trail = []; $("events").innerHTML = ""; C.frames = 0; C.states = 0; C.events = 0;
  makePlots(0);
  const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws?robot=${encodeURIComponent(robot)}` + (token ? `&token=${encodeURIComponent(token)}` : "");
  ws = new WebSocket(url);
  ws.onopen = () => { $("conn").textContent = "live: " + robot; $("conn").className = "badge ok"; };
  ws.onclose = () => { $("conn").textContent = "disconnected"; $("conn").className = "badge bad"; setTimeout(() => connect(robot), 1000); };
  ws.onmessage = m => {
    const f = JSON.parse(m.data); C.frames++;
    const now = performance.now(); C.lastFrameAt = now; C.frameTimes.push(now); while (C.frameTimes.length > 50) C.frameTimes.shift();
    for (const s of f.states) { pushState(s); C.states++; if (s.tool) trail.push(s.tool); }
    if (trail.length > 600) trail.splice(0, trail.length - 600);
    if (f.states.length) { C.last = f.states[f.states.length - 1]; scheduleDraw(); }
    if (f.events.length) showEvents(f.events);
    if (C.frameTimes.length > 5) {
      const dt = (C.frameTimes[C.frameTimes.length - 1] - C.frameTimes[0]) / (C.frameTimes.length - 1);
      C.frameRate = 1000 / dt; $("ws-rate").textContent = C.frameRate.toFixed(0) + " frames/s";
    }
  };
  loadExamples(robot);
}

// ------------------------------------------------------------------ robots
async function refreshRobots() {
  const data = await api("/api/robots"); const sel = $("robot-select");
  const alive = (data.robots || []).filter(r => r.alive);
  $("robot-count").textContent = alive.length + " robot(s)";
  const names = alive.map(r => r.robot);
  if (names.join() !== [...sel.options].map(o => o.value).join()) {
    sel.innerHTML = names.map(n => `<option value="${esc(n)}">${esc(n)}</option>`).join("");
    if (names.length && (!C.robot || !names.includes(C.robot))) connect(names[0]);
    else if (C.robot) sel.value = C.robot;
  }
}
$("robot-select").onchange = e => connect(e.target.value);

// ------------------------------------------------------------------ control
function showAnswer(el, a) {
  el.textContent = JSON.stringify(a, null, 1); el.classList.toggle("err", !a.ok);
}
async function control(action, body) {
  const a = await api(`/api/robots/${encodeURIComponent(C.robot)}/${action}`, body || {});
  C.answers.push(a); showAnswer($("answer"), a); return a;
}
$("btn-enable").onclick = () => control("enable");
$("btn-stop").onclick = () => control("stop", { mode: "path" });
$("btn-quick-stop").onclick = () => control("stop", { mode: "quick" });
$("btn-resume").onclick = () => control("resume");
$("override-slider").oninput = e => { $("override-value").textContent = e.target.value + " %"; };
$("override-slider").onchange = e => control("override", { factor: Number(e.target.value) / 100 });

// ------------------------------------------------------------------ programs
async function loadExamples(robot) {
  const data = await api(`/api/robots/${encodeURIComponent(robot)}/examples`);
  $("example-select").innerHTML = (data.examples || []).map(e => `<option value="${esc(e.name)}">${esc(e.name)} – ${esc(e.label)}</option>`).join("");
}
$("btn-load-example").onclick = async () => {
  const data = await api(`/api/robots/${encodeURIComponent(C.robot)}/examples/${encodeURIComponent($("example-select").value)}`);
  if (data.request) { $("request-text").value = JSON.stringify(data.request, null, 2); renderTree([]); }
};
$("request-file").onchange = async e => { const f = e.target.files[0]; if (f) { $("request-text").value = await f.text(); renderTree([]); } };

function parsePath(field) {  // "path.moves[1].target" -> ["path", "moves", 1, "target"]
  const out = []; field.replace(/([A-Za-z_]\w*)|\[(\d+)\]/g, (m, name, idx) => { out.push(name !== undefined ? name : Number(idx)); });
  return out;
}
function renderTree(errors) {
  const tree = $("request-tree"); let obj;
  try { obj = JSON.parse($("request-text").value || "{}"); } catch (e) { obj = undefined; }
  const byField = {};
  for (const err of errors) {  // attach each message to the deepest field of the request on its path
    const parts = parsePath(err.field || ""); let node = obj, at = [];
    for (const p of parts) { if (node !== null && typeof node === "object" && p in node) { node = node[p]; at.push(p); } else break; }
    const key = at.map(p => typeof p === "number" ? `[${p}]` : "." + p).join("").replace(/^\./, "");
    (byField[key] = byField[key] || []).push(err.message);
  }
  const lines = [];
  const walk = (v, key, path, depth) => {
    const msgs = byField[path] || [];
    const leaf = v === null || typeof v !== "object";
    const shown = leaf ? JSON.stringify(v) : Array.isArray(v) && v.every(x => typeof x === "number") ? JSON.stringify(v) : (Array.isArray(v) ? "[" : "{");
    lines.push(`<div class="field${msgs.length ? " has-error" : ""}" data-field="${esc(path)}" style="padding-left:${depth * 14}px">` +
      `<span class="key">${esc(key)}</span>: ${esc(shown)}${msgs.map(m => `<span class="field-error">${esc(m)}</span>`).join("")}</div>`);
    if (!leaf && !(Array.isArray(v) && v.every(x => typeof x === "number")))
      for (const [k, x] of Object.entries(v)) walk(x, Array.isArray(v) ? `[${k}]` : k, Array.isArray(v) ? `${path}[${k}]` : (path ? `${path}.${k}` : k), depth + 1);
  };
  if (obj === undefined) lines.push(`<div class="field${byField[""] ? " has-error" : ""}" data-field="">(not JSON)${(byField[""] || []).map(m => `<span class="field-error">${esc(m)}</span>`).join("")}</div>`);
  else walk(obj, "request", "", 0);
  tree.innerHTML = lines.join("");
}
function requestBody() {
  return { text: $("request-text").value, override: Math.min(100, Math.max(1, Number($("plan-override").value) || 100)) / 100 };
}
$("btn-validate").onclick = async () => {
  const a = await api(`/api/robots/${encodeURIComponent(C.robot)}/validate`, requestBody());
  renderTree(a.errors || []); $("plan-status").textContent = a.ok ? "valid" : "invalid: " + (a.errors || []).map(e => e.message).join("; ");
  C.lastValidation = a;
};
$("btn-plan").onclick = async () => {
  $("plan-status").textContent = "planning…"; if ($("btn-execute")) $("btn-execute").disabled = true;
  const a = await api(`/api/robots/${encodeURIComponent(C.robot)}/plan`, requestBody());
  C.planAnswers++; C.lastPlanAnswer = a; renderTree(a.errors || []);
  showAnswer($("plan-answer"), a.ok ? { ok: true, plan_id: a.plan.plan_id, duration: a.plan.duration, summary: a.plan.summary } : a);
  if (!a.ok) { $("plan-status").textContent = "refused: " + (a.errors || []).map(e => e.message).join("; "); return; }
  C.plan = a.plan; $("plan-status").textContent = `planned ${a.plan.plan_id}: ${fmt(a.plan.duration, 3)} s`;
  if ($("btn-execute")) $("btn-execute").disabled = false;
  showPlan(a.plan);
};
$("btn-execute").onclick = async () => {
  const a = await control("execute", { plan_id: C.plan.plan_id, approach: $("approach").checked });
  $("plan-status").textContent = a.ok ? `executing ${a.reply.execution_id}` : `refused: ${a.error.message}`;
};
let sdotPlot = null;
function showPlan(p) {
  $("plan-result").classList.remove("hidden");
  $("plan-summary").textContent = `${p.label || ""} plan ${p.plan_id}: ${fmt(p.duration, 3)} s at plan-time override ${Math.round(100 * (p.override || 1))} %`;
  $("moves").tBodies[0].innerHTML = p.moves.map(m => `<tr><td>${m.move}</td><td>${m.kind}</td><td>${fmt(m.duration, 4)}</td>` +
    `<td>${fmt(m.t_start, 3)} – ${fmt(m.t_end, 3)}</td><td>${fmt(m.s_start, 4)} – ${fmt(m.s_end, 4)} ${m.kind === "joint" ? "rad" : "m"}</td><td>${m.end}</td></tr>`).join("");
  $("blends").tBodies[0].innerHTML = p.blends.map(b => `<tr><td>${b.after_move}</td><td>${b.radius}</td><td>${fmt(b.t_start, 3)} – ${fmt(b.t_end, 3)}</td><td>${fmt(b.s_start, 4)} – ${fmt(b.s_end, 4)}</td></tr>`).join("");
  $("sdot-plot").innerHTML = ""; sdotPlot = null;
  if (p.sdot) {
    const marks = p.sdot;
    sdotPlot = new uPlot({ width: 560, height: 260, scales: { x: { time: false } },
      series: [{ label: "s" }, { label: "ṡ", stroke: "#1f77b4", width: 1.5 }],
      hooks: { draw: [u => {
        const ctx = u.ctx; ctx.save();
        for (const [a, b] of marks.blends) {
          const x0 = u.valToPos(a, "x", true), x1 = u.valToPos(b, "x", true);
          ctx.fillStyle = "rgba(255,127,14,0.28)"; ctx.fillRect(x0, u.bbox.top, x1 - x0, u.bbox.height);
        }
        ctx.strokeStyle = "#777"; ctx.setLineDash([5, 4]);
        marks.boundaries.forEach((s, i) => { const x = u.valToPos(s, "x", true); ctx.beginPath(); ctx.moveTo(x, u.bbox.top); ctx.lineTo(x, u.bbox.top + u.bbox.height); ctx.stroke(); });
        ctx.restore();
      }] } }, [marks.s, marks.sd], $("sdot-plot"));
  }
  $("path-png").src = p.png ? p.png + (token ? `?token=${encodeURIComponent(token)}` : "") : "";
  view3d.setPlan(p.path);
}

// ------------------------------------------------------------------ recordings
async function refreshRecordings() {
  const data = await api("/api/recordings");
  $("recordings-dir").textContent = Object.entries(data.directories || {}).map(([s, d]) => `${s}: ${d}`).join(", ");
  const q = token ? `?token=${encodeURIComponent(token)}` : "";
  $("recordings-table").tBodies[0].innerHTML = (data.recordings || []).map(r =>
    `<tr data-name="${esc(r.name)}" data-source="${esc(r.source || "")}"><td>${esc(r.source || "")}</td><td>${esc(r.start_time || "")}</td><td>${esc(r.label || "")}</td><td>${fmt(r.duration, 3)}</td>` +
    `<td>${esc(r.result || r.error || "")}</td><td>${r.peak_following_error === null || r.peak_following_error === undefined ? "–" : fmt(r.peak_following_error * 1e3, 4)}</td>` +
    `<td><a href="/api/recordings/${encodeURIComponent(r.log)}${q}" download>log</a> <a href="/api/recordings/${encodeURIComponent(r.sidecar)}${q}" download>sidecar</a></td>` +
    `<td><button class="dry-run" data-name="${esc(r.name)}">dry run</button></td></tr>`).join("");
  for (const b of document.querySelectorAll("button.dry-run")) b.onclick = async () => {
    $("dry-run-report").textContent = "checking " + b.dataset.name + "…";
    const rep = await api(`/api/recordings/${encodeURIComponent(b.dataset.name)}/dry-run`, {});
    C.lastDryRun = rep;
    $("dry-run-report").classList.toggle("err", !rep.ok);
    $("dry-run-report").textContent = rep.ok ? [`${rep.name}: ${rep.verdict}`, `${rep.samples} samples every ${rep.period * 1e3} ms, ${fmt(rep.duration, 4)} s`,
      `bus load: ${rep.bus_load}`, ...rep.notes.map(n => "note: " + n),
      ...rep.joints.map(j => `  ${j.joint}: peak ${fmt(j.peak_velocity)} rad/s (${(100 * j.velocity_fraction).toFixed(1)} %), ${fmt(j.peak_acceleration)} rad/s² (${(100 * j.acceleration_fraction).toFixed(1)} %)`)].join("\n")
      : `${rep.name}: refused: ${rep.error}`;
  };
}
$("btn-refresh-recordings").onclick = refreshRecordings;

// ------------------------------------------------------------------ start
(async () => {
  C.info = await api("/api/info");
  if (C.info.read_only) {
    $("mode").textContent = "read-only"; $("mode").className = "badge ro";
    $("controls").remove(); $("btn-execute").remove(); $("approach-label").remove();
  }
  renderTree([]);
  await refreshRobots(); setInterval(refreshRobots, 2000);
  refreshRecordings();
})();
