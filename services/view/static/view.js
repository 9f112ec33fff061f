// poker-view: the operator's page. One server-sent event stream feeds `S`; what changed is
// drawn once per animation frame. No build step, no library.
"use strict";

// the round's steps in order, with the conductor's timing key of each
const STEPS = [["dealing", "deal"], ["getting", "get_cards"], ["photo", "photo"], ["detecting", "detect"],
               ["arranging", "arrange"], ["confirming", "confirm"], ["playing", "play"],
               ["final look", "final_photo"], ["done", null]];
const STEP_NAMES = STEPS.map(s => s[0]);
const OPTIONAL = {confirming: "confirm", "final look": "final_photo"};  // shown once they happen
// while a round is held, its step (the command it waits to send) tells where it stands
const STEP_OF_COMMAND = {deal: "dealing", get: "getting", photo: "photo", detect: "detecting", arrange: "arranging",
                         show: "arranging", confirm: "confirming", play: "playing"};
const HOLDS = ["paused", "waiting_for_person"];
const ENDED = ["idle", "done", "aborted", "failed", "stopped"];
const SERVICES = ["conductor", "arm", "camera", "detector", "strategy", "sim"];
const ROWS = ["front", "middle", "back"];
const RANKS = ["A", "K", "Q", "J", "10", "9", "8", "7", "6", "5", "4", "3", "2"];
const SUITS = {S: "♠", H: "♥", D: "♦", C: "♣"};
const DECK = Object.keys(SUITS).flatMap(s => RANKS.map(r => r + s));
const TOTAL_STEPS = 13 + 1 + 1 + 1 + 13;  // gets, photo, read, arrange, plays

const S = {states: {}, alive: {}, phases: [], pictures: {}, derived: {}, link: "connecting",
           controls: false, why: "", past: null, lastEnd: null};
// for tests and the benchmark: when each phase change was drawn, and how many pictures were shown
window.__view = {phaseLog: [], shown: {camera: 0, annotated: 0}, received: source => (S.pictures[source] || {}).n || 0};
const unseen = [];

const $ = id => document.getElementById(id);
function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v; else if (k === "text") node.textContent = v; else node.setAttribute(k, v);
  }
  node.append(...children.filter(c => c !== null && c !== undefined));
  return node;
}
const conductor = () => S.states.conductor || {};
const fmt = (v, digits = 1) => (typeof v === "number" ? v.toFixed(digits) : "–");

function cardEl(text) {  // a face-down card when the card is not known
  if (!text) return el("span", {class: "card back"});
  const suit = text.slice(-1), rank = text.slice(0, -1);
  const red = suit === "H" || suit === "D" ? " red" : "";
  return el("span", {class: "card" + red, "data-card": text, title: text},
            el("b", {text: rank}), el("i", {text: SUITS[suit] || suit}));
}

// --- the token, the controls' access ---------------------------------------------------------
const token = (() => {
  const m = location.hash.match(/token=([^&]+)/);
  if (m) {
    sessionStorage.setItem("poker-view-token", decodeURIComponent(m[1]));
    history.replaceState(null, "", location.pathname + location.search);
  }
  return sessionStorage.getItem("poker-view-token");
})();
const authHeaders = () => (token ? {Authorization: "Bearer " + token} : {});

async function refreshAccess() {
  try {
    const reply = await (await fetch("/api/access", {headers: authHeaders()})).json();
    S.controls = reply.controls; S.why = reply.why; $("table").textContent = "· table " + reply.table;
  } catch (e) { S.controls = false; S.why = "the view is not reachable"; }
  mark("controls");
}

async function post(path, body, done) {
  say("…");
  try {
    const r = await fetch("/api/" + path, {method: "POST", body: JSON.stringify(body || {}),
                                           headers: {"Content-Type": "application/json", ...authHeaders()}});
    const reply = await r.json().catch(() => ({}));
    if (!r.ok) return say(`${reply.error || r.status}: ${reply.message || r.statusText}`, true);
    say(done);
  } catch (e) { say(`the view is not reachable (${e.message})`, true); }
}
function say(text, error = false) { const m = $("message"); m.textContent = text; m.className = error ? "error" : ""; }

// --- the stream --------------------------------------------------------------------------------
function connect() {
  const es = new EventSource("/events");
  es.onopen = () => { S.link = "live"; mark("link"); refreshAccess(); refreshPast(); };
  es.onmessage = e => receive(JSON.parse(e.data));
  es.onerror = () => {
    S.link = "reconnecting"; mark("link");
    if (es.readyState === EventSource.CLOSED) setTimeout(connect, 1000);
  };
}

function receive(m) {
  if (m.type === "snapshot") {
    Object.assign(S, {states: m.states, alive: m.alive, phases: m.phases, pictures: m.pictures, derived: m.derived});
    mark("all");
  } else if (m.type === "state") {
    S.states[m.service] = m.state; mark(m.service);
  } else if (m.type === "alive") {
    S.alive[m.service] = m.alive; mark("services");
  } else if (m.type === "phase") {
    if (S.phases.length && S.phases[S.phases.length - 1].round !== m.event.round) S.phases = [];
    S.phases.push(m.event); unseen.push(m.event); mark("phases");
  } else if (m.type === "picture") {
    S.pictures[m.source] = {n: m.n, meta: m.meta}; mark("pictures");
  } else if (m.type === "derived") {
    S.derived[m.name] = m.value; mark(m.name);
  }
}

// --- drawing -----------------------------------------------------------------------------------
const DRAW = {
  link: [drawLink], services: [drawServices, drawControls, drawRound], phases: [drawRound], pictures: [drawPictures],
  conductor: [drawRound, drawRack, drawHands, drawControls, drawManual, watchRounds], arm: [drawArm, drawControls],
  camera: [drawControls], read: [drawRack], greedy: [drawHands], controls: [drawControls, drawManual, drawLink],
  past: [drawPast],
};
const dirty = new Set();
let scheduled = false;
function mark(part) {
  if (part === "all") Object.keys(DRAW).forEach(p => dirty.add(p)); else if (DRAW[part]) dirty.add(part);
  if (!scheduled) { scheduled = true; requestAnimationFrame(draw); }
}
function draw() {
  scheduled = false;
  const todo = new Set([...dirty].flatMap(p => DRAW[p]));
  dirty.clear();
  todo.forEach(f => f());
  const seen = Date.now() / 1000;
  for (const ev of unseen.splice(0)) window.__view.phaseLog.push({phase: ev.phase, round: ev.round, sent: ev.time, seen});
}

function drawLink() {
  const link = $("link");
  link.dataset.link = S.link; link.textContent = S.link;
  const a = $("access");
  a.textContent = S.controls ? "controls" : "read-only"; a.title = S.why || "";
  a.dataset.controls = S.controls;
}

function drawServices() {
  const names = [...new Set([...SERVICES, ...Object.keys(S.alive)])];
  $("services").replaceChildren(...names.map(n => el("li", {"data-service": n, "data-alive": !!S.alive[n],
                                                             title: S.alive[n] ? "alive" : "not running", text: n})));
}

function currentStep(c) {
  const phase = HOLDS.includes(c.phase) ? STEP_OF_COMMAND[(c.step || "").split(" ")[0]] : c.phase;
  const played = (c.cards || []).some(e => e.where === "play");
  return (phase === "photo" || phase === "detecting") && played ? "final look" : phase;
}

function drawRound() {
  const c = conductor();
  $("round-id").textContent = c.round ?? "–";
  const phase = $("phase");
  phase.textContent = c.phase || "unknown"; phase.dataset.phase = c.phase || "unknown";
  const error = c.last_error && !c.hold && c.phase !== "done" ? "last error: " + c.last_error : "";
  const down = S.alive.conductor ? "" : "the conductor is not running (its last state is shown)";
  $("step").textContent = [down, c.step ? "step: " + c.step : "", error].filter(Boolean).join(" · ");
  $("step").classList.toggle("dead", !!down);
  const hold = $("hold");
  hold.hidden = !c.hold; hold.textContent = c.hold ? c.hold.reason : "";
  drawProgress(c);
  drawTimeline(c);
  $("phase-log").replaceChildren(...S.phases.map(e => el("li", {"data-phase": e.phase,
    text: `${new Date(e.time * 1000).toLocaleTimeString()} ${e.phase}${e.reason ? " (" + e.reason + ")" : ""}`})));
}

function drawProgress(c) {
  const cards = c.cards || [];
  const gets = cards.filter(e => e.where === "rack" || e.where === "play").length;
  const plays = cards.filter(e => e.where === "play").length;
  const at = STEP_NAMES.indexOf(currentStep(c));
  const past = name => (at > STEP_NAMES.indexOf(name) ? 1 : 0);
  const photo = past("photo"), read = past("detecting"), arranged = c.arrangement ? 1 : 0;
  const done = gets + photo + read + arranged + plays;
  $("progress-bar").style.width = `${(100 * done) / TOTAL_STEPS}%`;
  $("progress-text").textContent = `${done}/${TOTAL_STEPS}: ${gets}/13 got · photo ${photo ? "✓" : "–"} · ` +
    `read ${read ? "✓" : "–"} · arranged ${arranged ? "✓" : "–"} · ${plays}/13 played`;
}

function drawTimeline(c) {
  const timings = c.timings || {}, current = currentStep(c), at = STEP_NAMES.indexOf(current);
  const shown = STEPS.filter(([name]) => !OPTIONAL[name] || timings[OPTIONAL[name]] || name === current);
  $("timeline").replaceChildren(...shown.map(([name, key]) => {
    const t = key && timings[key], i = STEP_NAMES.indexOf(name);
    const status = i < at || (i === at && name === "done") ? "done" : i === at ? "current" : "pending";
    return el("li", {"data-step": name, "data-status": status}, name,
              t ? el("small", {text: `${fmt(t.wall_s, 2)} s wall · ${fmt(t.robot_s)} s robot`}) : null);
  }));
}

function roundRead(c) {
  const read = S.derived.read;
  return read && read.round === c.round ? read : null;
}

function drawRack() {
  const c = conductor(), read = roundRead(c), cards = c.cards || [];
  const slot = s => {
    const r = read && read.slots[s], entry = cards[s] || {};
    const there = entry.where === "rack" ? cardEl(null) : el("span", {class: "card empty"});
    const conf = !r ? "" : r.confidence === null ? (read.manual ? "by hand" : "") : r.confidence.toFixed(2);
    const played = entry.where === "play";
    return el("div", {class: "slot" + (played ? " played" : ""), "data-slot": s, "data-card": r ? r.card : "",
                      title: played ? `played: ${entry.place} ${entry.index}` : ""}, `slot ${s}`,
              r ? cardEl(r.card) : there,
              el("span", {class: "conf" + (r && r.confidence !== null && r.confidence < 0.5 ? " low" : ""), text: conf}));
  };
  // the far row (slots 6..12) above the near row (0..5), as the photo shows them
  const upper = [6, 7, 8, 9, 10, 11, 12].map(slot), lower = [0, 1, 2, 3, 4, 5].map(slot);
  $("slots").replaceChildren(...upper, el("div"), ...lower);
  drawReadPhoto(c, read);
}

function drawReadPhoto(c, read) {
  const img = $("read-photo"), src = read && read.photo ? `/api/rounds/${read.round}/photo.jpg` : "";
  if (img.getAttribute("src") !== src) { if (src) img.src = src; else img.removeAttribute("src"); }
  img.hidden = !src;
  $("read-caption").textContent = !read ? "not read yet" : read.manual ? "read by a person" :
    src ? `round ${read.round}: the photo the cards were read from` : "the read's photo is not on this machine";
}

const pictures = {camera: {shown: 0, loading: false}, annotated: {shown: 0, loading: false}};
function drawPictures() {
  for (const source of Object.keys(pictures)) showPicture(source);
  const meta = (S.pictures.annotated || {}).meta;
  if (meta) $("annotated-caption").textContent = `latest detection: ${meta.ok ? "13 cards read" : meta.problem || "not read"}`;
  const cam = (S.pictures.camera || {}).meta;
  if (cam) $("camera-caption").textContent = `camera frame ${cam.frame ?? ""} (${cam.width}×${cam.height})`;
}
function showPicture(source) {
  const p = pictures[source], want = (S.pictures[source] || {}).n || 0;
  if (p.loading || want <= p.shown) return;  // the newest is fetched once the previous one is drawn
  const img = $(source);
  p.loading = true;
  img.onload = img.onerror = () => { p.loading = false; p.shown = want; img.hidden = false; window.__view.shown[source]++; showPicture(source); };
  img.src = `/pictures/${source}.jpg?n=${want}`;
}

function handsEl(a, title, extra = "") {
  if (!a) return [];
  return [el("h3", {text: title}),
          ...ROWS.map(row => el("div", {class: "hand", "data-row": row}, el("b", {text: row}),
                                el("span", {}, ...a[row].map(card => cardEl(card))),
                                el("span", {class: "cat", text: (a.categories || {})[row] || ""}))),
          el("div", {class: "points", "data-points": a.expected_points,
                     text: `expected points ${a.expected_points >= 0 ? "+" : ""}${fmt(a.expected_points, 3)}${extra}`})];
}

function drawHands() {
  const c = conductor(), a = c.arrangement;
  const greedy = S.derived.greedy && S.derived.greedy.round === c.round ? S.derived.greedy : null;
  const g = greedy && greedy.arrangement;
  const gain = a && g ? ` (${a.expected_points - g.expected_points >= 0 ? "+" : ""}${fmt(a.expected_points - g.expected_points, 3)} over greedy)` : "";
  $("chosen").replaceChildren(...(a ? handsEl(a, `chosen split (${a.strategy})`, gain) : [el("p", {class: "muted", text: "no hands yet"})]));
  $("greedy").replaceChildren(...(g ? handsEl(g, "the paper's greedy split")
    : greedy && greedy.error ? [el("p", {class: "dead", text: "greedy split: " + greedy.error})] : []));
}

function drawArm() {
  const a = S.states.arm, alive = S.alive.arm;
  if (!a) return $("arm-table").replaceChildren(el("tr", {}, el("td", {class: "dead", text: "no arm service seen"})));
  const row = (k, v, cls = "") => el("tr", {"data-field": k}, el("th", {text: k}), el("td", {class: cls, text: v}));
  const six = (v, names, unit) => (v || []).map((x, i) => `${names[i]} ${fmt(x)}`).join("  ") + " " + unit;
  $("arm-table").replaceChildren(
    row("service", alive ? "alive" : "not running (last state shown)", alive ? "" : "dead"),
    row("joints", six(a.joints, ["J1", "J2", "J3", "J4", "J5", "J6"], "°")),
    row("pose", six(a.pose, ["x", "y", "z", "rx", "ry", "rz"], "mm / °")),
    row("gripper", a.gripper), row("activity", `${a.activity}${a.busy ? " (busy)" : ""}`),
    row("connected", a.connected ? "yes" : "no", a.connected ? "" : "fault"),
    row("fault", a.fault || "none", a.fault ? "fault" : ""),
    row("last error", a.last_error || "none"), row("robot time", `${fmt(a.robot_time_s)} s`));
}

function enable(name, on) { document.querySelectorAll(`[data-control="${name}"]`).forEach(b => { b.disabled = !on; }); }
function drawControls() {
  const c = conductor(), ok = S.controls && S.link === "live", up = !!S.alive.conductor;
  const running = up && !ENDED.includes(c.phase);
  enable("start", ok && up && !running); enable("deal", ok && up && !running);
  enable("pause", ok && running && !HOLDS.includes(c.phase)); enable("resume", ok && running && HOLDS.includes(c.phase));
  enable("abort", ok && running); enable("confirm", ok && c.phase === "confirming");
  enable("clear_fault", ok && !!(S.states.arm || {}).fault && S.alive.arm);
  enable("stream", ok && !!S.alive.camera);
  const hz = (S.states.camera || {}).stream_hz || 0;
  document.querySelector('[data-control="stream"]').textContent = hz > 0 ? `Live camera: on (${hz} Hz)` : "Live camera: off";
  document.querySelectorAll("#controls input, #pickers select").forEach(i => { i.disabled = !ok; });
  if (!S.controls && S.why) say(S.why);
}

// --- the manual read ---------------------------------------------------------------------------
function buildPickers() {
  $("pickers").replaceChildren(...Array.from({length: 13}, (_, s) => el("label", {}, `slot ${s}`,
    el("select", {"data-slot": s}, el("option", {value: "", text: "–"}),
       ...DECK.map(card => el("option", {value: card, text: card.slice(0, -1) + SUITS[card.slice(-1)]}))))));
  $("pickers").addEventListener("change", checkManual);
}
function manualRead() { return [...document.querySelectorAll("#pickers select")].map(s => s.value); }
function manualProblem(read) {
  const missing = read.flatMap((c, s) => (c ? [] : [s]));
  if (missing.length) return `choose a card for slot${missing.length > 1 ? "s" : ""} ${missing.join(", ")}`;
  const first = {};
  for (const [s, c] of read.entries()) {
    if (c in first) return `${c} is chosen twice: slots ${first[c]} and ${s}`;
    first[c] = s;
  }
  return "";
}
function checkManual() {
  const read = manualRead(), problem = manualProblem(read);
  const count = {};
  read.forEach(c => { if (c) count[c] = (count[c] || 0) + 1; });
  document.querySelectorAll("#pickers select").forEach(s => s.classList.toggle("bad", count[s.value] > 1));
  const check = $("manual-check");
  check.textContent = problem || "13 distinct cards: ready to send"; check.className = problem ? "" : "ok";
  enable("manual", S.controls && S.link === "live" && !problem);
  return problem;
}
function drawManual() {
  const waiting = conductor().phase === "waiting_for_person";
  $("manual").hidden = !waiting;
  if (waiting) checkManual();
}

// --- past rounds -------------------------------------------------------------------------------
async function refreshPast() {
  try {
    const r = await fetch("/api/rounds");
    const reply = await r.json();
    S.past = r.ok ? reply : {error: reply.message};
  } catch (e) { S.past = {error: e.message}; }
  mark("past");
}
function watchRounds() {  // the list changes when a round starts or ends
  const c = conductor(), key = `${c.round}:${ENDED.includes(c.phase)}`;
  if (S.past && S.lastEnd !== null && S.lastEnd !== key) refreshPast();
  S.lastEnd = key;
}
function drawPast() {
  if (!S.past) return;
  if (S.past.error) return $("past-table").replaceChildren(el("tr", {}, el("td", {class: "muted", text: S.past.error})));
  $("past-table").replaceChildren(el("tr", {}, ...["round", "started", "status", "expected points", "strategy", ""].map(h => el("th", {text: h}))),
    ...S.past.map(r => el("tr", {"data-round": r.id}, el("td", {text: "#" + r.id}),
      el("td", {text: new Date(r.created * 1000).toLocaleString()}), el("td", {text: r.status}),
      el("td", {text: fmt(r.expected_points, 3)}), el("td", {text: r.strategy || ""}),
      el("td", {}, el("a", {href: `/api/rounds/${r.id}/round.json`, target: "_blank", text: "round.json"}), " ",
         el("a", {href: `/api/rounds/${r.id}/photo.jpg`, target: "_blank", text: "photo"}), " ",
         el("button", {"data-past": r.id, text: "hands"})))));
}
async function showPast(id) {
  const r = await fetch(`/api/rounds/${id}/round.json`);
  const report = await r.json();
  if (!r.ok) return $("past-detail").replaceChildren(el("p", {class: "dead", text: report.message}));
  $("past-detail").replaceChildren(el("div", {class: "split"}, ...handsEl(report.arrangement, `round ${id}`)),
    el("img", {src: `/api/rounds/${id}/photo.jpg`, alt: `round ${id} photo`, style: "max-width: 480px"}));
}

// --- wiring ------------------------------------------------------------------------------------
function wire() {
  $("start-form").addEventListener("submit", e => {
    e.preventDefault();
    const seed = $("seed").value.trim();
    post("start", seed === "" ? {seed: Math.floor(Math.random() * 65536)} : {seed: Number(seed)}, "round started");
  });
  $("deal-form").addEventListener("submit", e => {
    e.preventDefault();
    post("start", {cards: $("cards").value.split(/[\s,]+/).filter(Boolean)}, "round started with these cards");
  });
  const simple = {pause: "pausing", resume: "resumed", abort: "aborting", confirm: "confirmed", clear_fault: "fault cleared"};
  for (const [verb, done] of Object.entries(simple)) {
    document.querySelector(`[data-control="${verb}"]`).addEventListener("click", () => post(verb, {}, done));
  }
  document.querySelector('[data-control="stream"]').addEventListener("click", () => {
    const on = ((S.states.camera || {}).stream_hz || 0) > 0;
    post("stream", {hz: on ? 0 : 5}, on ? "camera stream off" : "camera stream on");
  });
  $("manual").addEventListener("submit", e => {
    e.preventDefault();
    if (!checkManual()) post("confirm", {read: manualRead()}, "the 13 cards were sent");
  });
  $("past-table").addEventListener("click", e => { if (e.target.dataset.past) showPast(e.target.dataset.past); });
}

buildPickers();
wire();
mark("all");
connect();
