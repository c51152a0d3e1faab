// The rainbot console page: one WebSocket to the gateway; E-STOP on pointer down, a POST when the socket is down.
"use strict";
const meta = (n) => document.querySelector(`meta[name="${n}"]`).content;
let csrf = meta("csrf");
let role = meta("role"), user = meta("user");
const $ = (id) => document.getElementById(id);
const snap = { services: {}, observations: [], estop: null, cell: "", fleet: null };
const rb = window.rb = { pressT: null, estopMs: [], domMs: [], lastHb: 0, connected: false };
let ws = null, backoff = 500, nextId = 1;

function text(el, s) { if (el) el.textContent = s; }
function show(el, on) { if (el) el.classList.toggle("hidden", !on); }
function say(message, error) {
  const m = $("msg"); if (!m) return;
  text(m, message); m.classList.toggle("error", !!error); show(m, !!message);
}

// ----------------------------------------------------------------- the connection
function connect() {
  ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.onmessage = (ev) => onMessage(JSON.parse(ev.data));
  ws.onclose = () => { rb.connected = false; lost(); setTimeout(connect, backoff); backoff = Math.min(backoff * 2, 5000); };
}
function lost() {
  const b = $("banner"); if (!b) return;
  text(b, "connection lost: reconnecting…"); b.className = "banner lost";
}
setInterval(() => {  // a heartbeat every second; three missed and the connection is called lost
  if (rb.connected && Date.now() - rb.lastHb > 3000) { rb.connected = false; lost(); try { ws.close(); } catch (e) {} }
}, 250);

function send(msg) {
  if (!ws || ws.readyState !== WebSocket.OPEN) { say("not connected to the bench", true); return false; }
  msg.id = nextId++;
  ws.send(JSON.stringify(msg));
  return true;
}

function onMessage(msg) {
  switch (msg.type) {
    case "snapshot":
      Object.assign(snap, msg.value); role = msg.role; user = msg.user || "";
      csrf = msg.csrf;  // a restarted gateway gives a fresh one
      for (const i of document.querySelectorAll('input[name="csrf"]')) i.value = csrf;
      rb.connected = true; rb.lastHb = Date.now(); backoff = 500;
      const b = $("banner"); if (b) { text(b, "connected"); b.className = "banner ok"; }
      renderAll(); break;
    case "hb": rb.lastHb = Date.now(); break;
    case "service":
      snap.services[msg.value.name] = msg.value; renderServices(); renderRun(); renderProposal(); renderTwin();
      renderDoctor();
      if (msg.value.name === "gantry" && msg.because === "state") rb.domMs.push(Date.now() - Date.parse(msg.value.ts));
      break;
    case "observation": snap.observations.push(msg.value); renderPlot(); break;
    case "cell": if (snap.fleet) { snap.fleet[msg.cell] = msg.value; renderFleet(); } break;
    case "estop": snap.estop = msg.value; renderEstop(); break;
    case "result": if (msg.result && msg.result.acks) { snap.estop = msg.result; renderEstop(); } say(""); break;
    case "error": say(msg.message, true); break;
  }
}

// ----------------------------------------------------------------- E-STOP
function estop() {
  rb.pressT = performance.now();
  const s = $("stopped"); text(s, "E-STOP sent…"); show(s, true);
  if (ws && ws.readyState === WebSocket.OPEN) { send({ type: "estop" }); return; }
  fetch("/api/estop", { method: "POST", headers: { "X-CSRF-Token": csrf }, credentials: "same-origin" })
    .then((r) => r.json()).then((r) => { snap.estop = r.result; renderEstop(); })
    .catch((e) => say(`E-STOP could not reach the gateway (${e}): use the printer's own stop`, true));
}
$("estop").addEventListener("pointerdown", (ev) => { ev.preventDefault(); estop(); });
$("estop").addEventListener("keydown", (ev) => { if (ev.key === "Enter" || ev.key === " ") estop(); });

function renderEstop() {
  const e = snap.estop, s = $("stopped"); if (!e || !s) return;
  s.replaceChildren();
  const h = document.createElement("h2");
  h.textContent = e.ok ? "E-STOP: every actuator latched" : "E-STOP: NOT CONFIRMED by " + [...e.unconfirmed, ...Object.keys(e.down)].join(", ");
  s.append(h);
  for (const [name, a] of Object.entries(e.acks)) {
    const p = document.createElement("p"); p.dataset.ack = name;
    p.textContent = `${name}: ${a.latched ? "latched" : "acknowledged (nothing to latch)"}, halt ${a.halt_ms.toFixed(1)} ms, ack after ${a.ms.toFixed(1)} ms`;
    s.append(p);
  }
  for (const [name, why] of Object.entries(e.down)) {
    const p = document.createElement("p"); p.className = "latched"; p.textContent = `${name}: ${why}`; s.append(p);
  }
  show(s, true);
  if (rb.pressT !== null) { rb.estopMs.push(performance.now() - rb.pressT); rb.pressT = null; }
}

// ----------------------------------------------------------------- what the bench is doing
function renderAll() {
  text($("cell"), `bench ${snap.cell}`);
  text($("who"), user ? `operator ${user}` : "viewer (E-STOP and pause only)");
  show($("login"), !user); show($("logout"), !!user);
  for (const b of document.querySelectorAll("[data-operator]")) {
    b.disabled = role !== "operator"; if (role !== "operator") b.title = "needs an operator login";
  }
  renderServices(); renderRun(); renderProposal(); renderPlot(); renderTwin(); renderFleet(); renderDoctor();
  if (snap.estop) renderEstop();
}

// ----------------------------------------------------------------- a fleet: an overview and a panel per cell
function el(tag, textContent, attrs) {
  const e = document.createElement(tag); if (textContent !== undefined) e.textContent = textContent;
  Object.assign(e.dataset, attrs || {}); return e;
}
function renderFleet() {
  const box = $("fleet"); if (!box) return;
  show(box, !!snap.fleet); if (!snap.fleet) return;
  const body = document.querySelector("#fleet-table tbody"), panels = $("cell-panels");
  body.replaceChildren(); panels.replaceChildren();
  for (const [cell, c] of Object.entries(snap.fleet).sort((a, b) => a[0].localeCompare(b[0]))) {
    const svcs = Object.values(c.services).sort((a, b) => a.name.localeCompare(b.name));
    const run = c.services.run && c.services.run.alive && c.services.run.data ? c.services.run.data : null;
    const latched = svcs.filter((s) => s.alive && s.estopped).map((s) => s.name);
    const tr = el("tr", undefined, { cell });
    for (const t of [cell, run ? `${run.state} ${run.step}/${run.steps}` : "no run", String(c.trials),
      c.best === null ? "-" : c.best.toFixed(4), latched.join(", ") || "none"]) tr.append(el("td", t));
    if (latched.length) tr.children[4].className = "latched";
    body.append(tr);
    const p = el("section", undefined, { cell }); p.className = "cell-panel";
    p.append(el("h3", cell));
    p.append(el("p", !run ? "no run service" : run.state === "idle" ? "no run in hand"
      : `${run.plan}: ${run.state}${run.message ? " · " + run.message : ""}`));
    const prog = el("progress"); prog.max = 1; prog.value = run ? run.progress || 0 : 0; p.append(prog);
    const ul = el("ul");
    for (const s of svcs) {
      const state = serviceState(s);
      const li = el("li", `${s.name}: ${state}`, { service: s.name });
      if (s.alive && s.estopped) {
        const b = el("button", "reset"); b.type = "button"; b.disabled = role !== "operator";
        b.addEventListener("click", () => reset(s.name, cell));
        li.append(" ", b);
      }
      ul.append(li);
    }
    p.append(ul);
    const btns = el("div"); btns.className = "buttons";
    for (const verb of ["pause", "resume", "abort"]) {
      const b = el("button", verb, { cellRun: verb }); b.type = "button";
      b.disabled = !run || (verb !== "pause" && role !== "operator");
      b.addEventListener("click", () => send(verb === "pause" ? { type: "pause", cell } : { type: "run", verb, cell }));
      btns.append(b);
    }
    p.append(btns);
    const q = el("ol"); q.className = "queue"; renderQueue(q, run ? run.queue : [], cell); p.append(q);
    if (c.last) p.append(el("p", `last: trial ${c.last.trial} ${c.last.candidate.join("/")} → ${c.last.value.toFixed(4)}`));
    panels.append(p);
  }
}

function renderServices() {
  const body = document.querySelector("#services tbody"); if (!body) return;
  body.replaceChildren();
  let stopped = false;
  for (const s of Object.values(snap.services).sort((a, b) => a.name.localeCompare(b.name))) {
    const tr = document.createElement("tr"); tr.dataset.service = s.name;
    const state = serviceState(s);
    if (s.alive && s.estopped) stopped = true;
    const cells = [s.name, state, s.last_event ? `${s.last_event.kind}${s.last_event.op ? " (" + s.last_event.op + ")" : ""}` : ""];
    for (const c of cells) { const td = document.createElement("td"); td.textContent = c; tr.append(td); }
    tr.children[1].className = !s.alive ? "lost-svc" : s.estopped ? "latched" : "";
    const td = document.createElement("td");
    if (s.alive) {
      const btn = document.createElement("button"); btn.type = "button"; btn.textContent = "reset";
      btn.dataset.reset = s.name; btn.disabled = role !== "operator";
      btn.addEventListener("click", () => reset(s.name)); td.append(btn);
    }
    tr.append(td); body.append(tr);
  }
  document.body.classList.toggle("stopped", stopped);
  const g = snap.services.gantry;
  const p = g && g.data && g.data.position;
  text($("position"), p ? p.map((v) => v.toFixed(1)).join(", ") + (g.data.homed_axes === "xyz" ? "" : " (not homed)") : "-");
}

function serviceState(s) {
  return !s.alive ? "lost" : s.estopped ? "LATCHED" : s.fault ? `fault: ${s.fault}` : s.busy ? "busy" : "ready";
}

function reset(name, cell) {  // cell: a fleet panel's (default: the console's own)
  const what = name === "gantry" ? "The printer restarts (FIRMWARE_RESTART) and must home again before any move."
    : name === "pipette" ? "Every relay is switched off and the pipette accepts commands again."
    : "The service's latch is cleared.";
  if (window.confirm(`Reset ${cell ? cell + "/" : ""}${name}? ${what}`)) {
    send(cell ? { type: "reset", cell, service: name } : { type: "reset", service: name });
  }
}

function renderQueue(list, items, cell) {  // each queued run, with start-next and remove for an operator
  list.replaceChildren();
  for (const it of items || []) {
    const li = el("li", `${it.name} (${it.kind}) `, { item: it.item });
    for (const verb of ["start", "remove"]) {
      const b = el("button", verb === "start" ? "start next" : "remove", { queue: verb }); b.type = "button";
      b.disabled = role !== "operator";
      b.addEventListener("click", () => send(cell ? { type: "queue", verb, item: it.item, cell }
        : { type: "queue", verb, item: it.item }));
      li.append(b, " ");
    }
    list.append(li);
  }
  if (!(items || []).length) list.append(el("li", "nothing queued"));
}
function renderRun() {
  const r = snap.services.run, line = $("run-line"); if (!line) return;
  if (!r || !r.alive || !r.data) { text(line, "no run service"); $("run-progress").value = 0; renderQueue($("queue"), []); return; }
  const d = r.data;
  text(line, d.state === "idle" ? "no run in hand" + (d.last ? ` · last: ${d.last.name} ${d.last.state}` : "")
    : `${d.plan}: ${d.state}, step ${d.step} of ${d.steps}${d.message ? " · " + d.message : ""}`);
  $("run-progress").value = d.progress || 0;
  renderQueue($("queue"), d.queue);
}
for (const b of document.querySelectorAll("[data-run]")) {
  b.addEventListener("click", () => send(b.dataset.run === "pause" ? { type: "pause" } : { type: "run", verb: b.dataset.run }));
}

function renderProposal() {
  const c = snap.services.ceid, line = $("proposal-line"); if (!line) return;
  const pending = c && c.alive && c.data && c.data.pending;
  const list = $("candidates"); list.replaceChildren();
  const idx = $("edit-index"); idx.replaceChildren();
  for (const id of ["approve", "reject", "edit"]) $(id).disabled = !pending || role !== "operator";
  if (!pending) { text(line, "nothing waiting for approval"); return; }
  text(line, `trial ${c.data.trial}: ${pending.length} candidates (version ${c.data.version})`);
  pending.forEach((cand, i) => {
    const li = document.createElement("li"); li.textContent = cand.join("/"); list.append(li);
    const o = document.createElement("option"); o.value = i; o.textContent = i + 1; idx.append(o);
  });
}
const version = () => snap.services.ceid.data.version;
$("approve").addEventListener("click", () => send({ type: "approve", version: version() }));
$("reject").addEventListener("click", () => send({ type: "reject", version: version() }));
$("edit").addEventListener("click", () => {
  const cand = $("edit-candidate").value.trim();
  if (!/^\d+(,\d+)*$/.test(cand)) { say(`--candidate: '${cand}' is not comma-separated integers`, true); return; }
  send({ type: "edit", version: version(), index: Number($("edit-index").value), candidate: cand });
});

function renderPlot() {
  const svg = $("plot"); if (!svg) return;
  svg.replaceChildren();
  const obs = snap.observations; if (!obs.length) return;
  const max = Math.max(...obs.map((o) => o.value)) || 1, n = obs.length;
  const pts = (key) => obs.map((o, i) => `${(i / Math.max(n - 1, 1)) * 290 + 5},${95 - (o[key] / max) * 90}`).join(" ");
  for (const [key, color] of [["value", "#999"], ["best", "#d00"]]) {
    const pl = document.createElementNS("http://www.w3.org/2000/svg", "polyline");
    pl.setAttribute("points", pts(key)); pl.setAttribute("fill", "none"); pl.setAttribute("stroke", color);
    svg.append(pl);
  }
}

$("home").addEventListener("click", () => send({ type: "home" }));
$("to-well").addEventListener("click", () => send({ type: "to_well", labware: $("labware").value.trim(), well: $("well").value.trim() || "A1" }));

const phone = window.matchMedia("(max-width: 600px)");  // a phone: the twin's own phone layout
phone.addEventListener("change", () => renderTwin());

function renderTwin() {
  const t = snap.services.twin, box = $("twin"); if (!box) return;
  const d = (t && t.alive && t.data) || {}, pick = (phone.matches && d.phone_url) || d.url;
  const url = /^https?:\/\//.test(pick || "") ? pick : null;  // never a script URL
  const frame = box.querySelector("iframe");
  if (!url) { if (frame) frame.remove(); text($("twin-line"), "the twin is not running"); return; }
  if (frame && frame.dataset.url === url) return;
  if (frame) frame.remove();
  const f = document.createElement("iframe"); f.className = "twin-frame"; f.src = url; f.dataset.url = url;
  f.title = "the live twin (Rerun)"; box.append(f);
  text($("twin-line"), "the bench in 3D (needs WebGL; everything above works without it)");
}

const loginSaid = { failed: "login refused: wrong name or password", throttled: "too many failed logins: wait, then try again",
  gate: "login impossible: the operators' gate (rainbot-svc gate) does not answer" }[new URLSearchParams(location.search).get("login")];
if (loginSaid) say(loginSaid, true);
if (document.body.dataset.mode !== "login") connect();  // the login view has no socket: its E-STOP is a POST

// ----------------------------------------------------------------- the bring-up (rainbot-svc doctor --console)
function renderDoctor() {
  const d = snap.services.doctor, box = $("doctor"); if (!box) return;
  const on = !!(d && d.alive && d.data); show(box, on); if (!on) return;
  text($("doctor-said"), (d.data.said || []).slice(-12).join("\n"));
  const q = d.data.question, choices = $("doctor-choices");
  choices.replaceChildren();
  text($("doctor-question"), q ? q.text : "working…");
  if (!q) return;
  const answer = (a) => send({ type: "doctor", key: q.key, answer: a });
  const operator = role === "operator";
  if (q.choices) {
    for (const c of q.choices) {
      const b = el("button", c, { answer: c }); b.type = "button"; b.disabled = !operator;
      b.addEventListener("click", () => answer(c)); choices.append(b);
    }
  } else {
    const i = document.createElement("input"); i.id = "doctor-text"; i.size = 16;
    const b = el("button", "answer", { answer: "" }); b.type = "button"; b.disabled = !operator;
    b.addEventListener("click", () => answer(i.value)); choices.append(i, b);
  }
  if (!operator) choices.title = "needs an operator login";
}
