// cellctl web HMI: one card per cell, kept live from the server's event stream (/api/stream).
// Plain JS, no build step. Every text from the network goes into the page as text, never as HTML.
"use strict";

// ---- Tile numbering: the ONE place that says which number a tile has ---------------------------
// The plan view sends each tile with `seq` (its number in the journal: the plan's own `number`
// where tiles carry one, else its place in the plan's execution order; the index of the job's
// tile_states), `index` and `id` (the plan's tile id). Change these functions, and nothing else,
// when the cell's numbering changes.
const Tiles = {
  key(t) { return t.seq; },                                  // index into cell.tiles.states, in_doubt
  number(t) { return t.number !== undefined ? t.number : t.seq; }, // shown on the tile; `decide` takes it
  label(t) { return `#${Tiles.number(t)} ${t.id} (pass ${t.pass})`; },
  byNumber(cell, n) { return (cell.plan?.view?.tiles || []).find(t => Tiles.number(t) === n); },
  state(cell, t) {
    const s = cell.tiles && cell.tiles.job === cell.job ? cell.tiles.states[Tiles.key(t)] : undefined;
    if ((s === undefined || s === "planned") && cell.job_info?.status === "rejected") return "rejected";
    return s || "planned";
  },
};

const PACKML = [["reset", "Reset", "go"], ["start", "Start", "go"], ["hold", "Hold", ""], ["unhold", "Unhold", ""],
  ["suspend", "Suspend", ""], ["unsuspend", "Unsuspend", ""], ["stop", "Stop", "danger"],
  ["abort", "Abort", "danger"], ["clear", "Clear", ""]];
const KNOWN_PROGRESS = new Set(["job", "name", "phase", "state", "tile", "tiles", "in_doubt", "counts", "eta_s", "ts", "cell"]);
const STATES = ["planned", "firing", "done", "skipped", "in_doubt", "rejected"];
const SVGNS = "http://www.w3.org/2000/svg";

const cells = {};
const me = { operator: null, login: "name" };
const cards = {};
window.cellctlHmi = { cells, shown: [], firstState: null, Tiles };  // for diagnostics and the tests (apply is added below)

// ---- small helpers --------------------------------------------------------------------------------
function h(tag, attrs, ...kids) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") el.className = v; else if (k.startsWith("on")) el.addEventListener(k.slice(2), v);
    else el.setAttribute(k, v === true ? "" : v);
  }
  for (const k of kids.flat()) if (k !== null && k !== undefined) el.append(k.nodeType ? k : String(k));
  return el;
}
function s(tag, attrs) {
  const el = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs || {})) el.setAttribute(k, v);
  return el;
}
const pts = poly => poly.map(p => p.join(",")).join(" ");
const TIME = new Intl.DateTimeFormat([], { hour: "2-digit", minute: "2-digit", second: "2-digit", hour12: false });
const DATE = new Intl.DateTimeFormat([], { dateStyle: "short", timeStyle: "medium", hour12: false });
function fmtTime(ts) { return ts ? TIME.format(new Date(ts * 1000)) : ""; }
function fmtDate(ts) { return ts ? DATE.format(new Date(ts * 1000)) : ""; }
function fmtDur(sec) {
  if (sec === null || sec === undefined) return "";
  sec = Math.round(sec); const m = Math.floor(sec / 60), r = sec % 60;
  return m ? `${m} min ${String(r).padStart(2, "0")} s` : `${r} s`;
}
function fmtValue(v, depth = 0) {
  if (v === null || v === undefined) return "–";
  if (typeof v === "number") return Number.isInteger(v) ? String(v) : v.toPrecision(4).replace(/\.?0+$/, "");
  if (typeof v !== "object") return String(v);
  if (depth > 2) return JSON.stringify(v);
  if (Array.isArray(v)) return v.length <= 8 && v.every(x => typeof x !== "object") ? v.map(x => fmtValue(x)).join(", ") : kvTable(Object.fromEntries(v.map((x, i) => [i, x])), depth + 1);
  return kvTable(v, depth + 1);
}
function kvTable(obj, depth = 0) {
  return h("table", {}, Object.entries(obj).map(([k, v]) => h("tr", {}, h("th", {}, k.replace(/_/g, " ")), h("td", {}, fmtValue(v, depth)))));
}

// ---- the server ------------------------------------------------------------------------------------
async function api(path, body) {
  const opts = body === undefined ? {} : { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) };
  const r = await fetch(path, opts);
  let data;
  try { data = await r.json(); } catch { data = { ok: false, error: `HTTP ${r.status}` }; }
  if (!r.ok && data.ok === undefined) data.ok = false;
  return data;
}

async function send(cellId, name, args, button) {
  const card = cards[cellId];
  const answer = card.querySelector(".controls > .answer");
  if (button) button.classList.add("busy");
  answer.className = "answer"; answer.textContent = `${name}: sent…`;
  let reply;
  try { reply = await api(`/api/cells/${encodeURIComponent(cellId)}/cmd/${name}`, args || {}); }
  catch (e) { reply = { ok: false, error: `${name} not sent: ${e}` }; }
  if (button) button.classList.remove("busy");
  answer.className = "answer " + (reply.ok ? "ok" : "refused");
  answer.textContent = reply.ok ? `${reply.operator || ""}: ${reply.message || name + " accepted"}`
                                : `Refused: ${reply.error || "no answer"}`;
  answer.dataset.command = name;
  answer.dataset.ok = reply.ok ? "true" : "false";
  return reply;
}

function connect() {
  const link = document.getElementById("link");
  const es = new EventSource("/api/stream");
  es.addEventListener("snapshot", e => {
    const snap = JSON.parse(e.data);
    for (const k of Object.keys(cells)) delete cells[k];
    Object.assign(cells, snap.cells);
    me.operator = snap.operator; me.login = snap.login;
    if (snap.title) { document.title = snap.title; document.getElementById("title").textContent = snap.title; }
    link.className = "link up"; link.textContent = "live";
    renderLogin();
    for (const cell of Object.values(cells)) render(cell, null);
  });
  es.onmessage = e => apply(JSON.parse(e.data));
  es.onerror = () => { link.className = "link down"; link.textContent = "reconnecting…"; };
}

// Messages are applied to the model as they come; the page is drawn at most every 15 ms for
// whatever changed, so a burst of changes costs one render, not one per message.
const pending = new Map();  // cell id -> Set of changed keys ("events" for the log)
let pendingShown = [];
let flushScheduled = false;
function apply(msg) {
  const cell = cells[msg.cell] || (cells[msg.cell] = { cell: msg.cell, events: [], faults: [] });
  const keys = pending.get(msg.cell) || new Set();
  if (msg.set) {
    Object.assign(cell, msg.set);
    for (const k of Object.keys(msg.set)) keys.add(k);
    if (msg.set.state !== undefined || msg.set.state_ts !== undefined)
      pendingShown.push({ cell: msg.cell, state: cell.state, ts: cell.state_ts, arrived: (performance.timeOrigin + performance.now()) / 1000 });
  }
  if (msg.event) {
    cell.events = (cell.events || []).concat([msg.event]).slice(-60);
    keys.add("events");
  }
  pending.set(msg.cell, keys);
  if (!flushScheduled) {
    flushScheduled = true;
    setTimeout(flush, 15);  // not requestAnimationFrame: a page in the background gets none
  }
}
function flush() {
  if (!flushScheduled) return;
  flushScheduled = false;
  const work = [...pending.entries()];
  pending.clear();
  for (const [id, keys] of work) render(cells[id], [...keys]);
  const now = (performance.timeOrigin + performance.now()) / 1000;
  const hmi = window.cellctlHmi;
  for (const sh of pendingShown) hmi.shown.push({ ...sh, at: now });
  pendingShown = [];
  if (hmi.shown.length > 5000) hmi.shown.splice(0, 1000);
}

// ---- login -----------------------------------------------------------------------------------------
function renderLogin() {
  const who = document.getElementById("who");
  const logged = !!me.operator;
  who.textContent = logged ? `Operator: ${me.operator}` : "";
  for (const id of ["login-name", "login-button"]) document.getElementById(id).hidden = logged;
  document.getElementById("login-password").hidden = logged || me.login !== "zenoh";
  document.getElementById("logout-button").hidden = !logged;
}

function setupLogin() {
  const form = document.getElementById("login"), answer = document.getElementById("login-answer");
  form.addEventListener("submit", async e => {
    e.preventDefault();
    answer.textContent = "";
    const r = await api("/api/login", { operator: form.operator.value.trim(), password: form.password.value });
    form.password.value = "";
    if (!r.ok) { answer.textContent = r.error; return; }
    me.operator = r.operator; renderLogin();
  });
  document.getElementById("logout-button").addEventListener("click", async () => {
    await api("/api/logout", {}); me.operator = null; renderLogin();
  });
}

// ---- one card per cell --------------------------------------------------------------------------------
function card(cell) {
  if (cards[cell.cell]) return cards[cell.cell];
  document.getElementById("no-cells")?.remove();
  const id = cell.cell;
  const loadForm = h("form", { class: "load-form", onsubmit: e => {
    e.preventDefault();
    const f = e.target, job = { name: f.jobname.value.trim() || "job" };
    for (const k of ["work_order", "part_serial", "notes"]) if (f[k].value.trim()) job[k] = f[k].value.trim();
    send(id, "load", { job }, f.querySelector("button"));
  } },
    h("label", {}, "name"), h("input", { name: "jobname", value: "", placeholder: "door panel" }),
    h("label", {}, "work order"), h("input", { name: "work_order", placeholder: "WO-…" }),
    h("label", {}, "part serial"), h("input", { name: "part_serial", placeholder: "SN-…" }),
    h("label", {}, "notes"), h("textarea", { name: "notes" }),
    h("span"), h("button", { type: "submit", class: "go", "data-command": "load" }, "Load"));
  const reason = h("input", { class: "reason", placeholder: "reason for rejecting", size: 30 });
  const el = h("section", { class: "cell", "data-cell": id },
    h("header", {},
      h("h2", {}, h("span", { class: "alive", title: "liveliness" }), " ", id, " ", h("span", { class: "name" })),
      h("span", { class: "state", "data-field": "state" }, "?"),
      h("span", { class: "mode" }), h("span", { class: "phase" })),
    h("div", { class: "body" }, h("div", { class: "left" },
    h("div", { class: "job" }),
    h("div", { class: "progress" }, h("div", { class: "bar" }, h("div", { class: "fill" })), h("span", { class: "ptext" })),
    h("div", { class: "extras" }),
    h("div", { class: "controls" },
      h("div", { class: "packml" }, PACKML.map(([c, label, cls]) =>
        h("button", { class: cls, "data-command": c, onclick: e => send(id, c, {}, e.target) }, label))),
      h("details", { class: "load" }, h("summary", {}, "Load a job"), loadForm),
      h("div", { class: "modes" }, "unit mode ",
        h("select", { class: "mode-select", "aria-label": "unit mode" }, ["production", "maintenance", "manual"].map(m => h("option", { value: m }, m))),
        " ", h("button", { "data-command": "mode", onclick: e => send(id, "mode", { mode: e.target.parentNode.querySelector("select").value }, e.target) }, "Set mode")),
      h("div", { class: "approval", hidden: true },
        h("b", {}, "The plan waits for approval."),
        h("button", { class: "go", "data-command": "approve", onclick: e => send(id, "approve", {}, e.target) }, "Approve plan"),
        reason,
        h("button", { class: "danger", "data-command": "reject", onclick: e => send(id, "reject", reason.value.trim() ? { reason: reason.value.trim() } : {}, e.target) }, "Reject")),
      h("div", { class: "decisions", hidden: true }),
      h("div", { class: "answer", role: "status" })),
    h("div", { class: "interlocks" }),
    h("div", { class: "faults" })),
    h("div", { class: "right" },
    h("div", { class: "planbox" },
      h("div", { class: "legend" }, STATES.map(st => h("span", {}, h("i", { style: `background: var(--${st})` }), st.replace("_", " "))),
        h("select", { class: "pass", hidden: true, onchange: () => renderPlan(cells[id]) })),
      document.createElementNS(SVGNS, "svg")),
    h("div", { class: "events" }, h("h3", {}, "Events"), h("ol")),
    h("details", { class: "journal", ontoggle: e => e.target.open && loadJobs(id) },
      h("summary", {}, "Journal: jobs and their history"),
      h("button", { onclick: () => loadJobs(id) }, "Refresh"), h("div", { class: "jobs" }), h("div", { class: "history" })))));
  const main = document.getElementById("cells");
  const after = Object.keys(cards).sort().find(k => k > id);
  main.insertBefore(el, after ? cards[after] : null);
  cards[id] = el;
  return el;
}

const SECTIONS = {
  header: ["alive", "name", "state", "mode", "cause", "progress", "job"],
  progress: ["progress", "job_info", "job", "status_extra"],
  controls: ["progress", "in_doubt", "plan", "job_info"],
  plan: ["plan"],
  tiles: ["tiles", "in_doubt", "job_info", "job"],
  interlocks: ["interlocks", "laser_enable"],
  faults: ["faults", "last_fault"],
  events: ["events"],
};

function render(cell, keys) {
  const want = sec => keys === null || SECTIONS[sec].some(k => keys.includes(k));
  card(cell);
  if (want("header")) renderHeader(cell);
  if (want("progress")) renderProgress(cell);
  if (want("plan")) renderPlan(cell);
  else if (want("tiles")) colourTiles(cell);
  if (want("controls")) renderControls(cell);
  if (want("interlocks")) renderInterlocks(cell);
  if (want("faults")) renderFaults(cell);
  if (want("events")) renderEvents(cell);
  if (cell.state && window.cellctlHmi.firstState === null) window.cellctlHmi.firstState = performance.now();
}

function renderHeader(cell) {
  const el = cards[cell.cell];
  el.querySelector(".alive").className = "alive" + (cell.alive ? " yes" : "");
  el.classList.toggle("gone", !cell.alive);
  el.querySelector(".alive").title = cell.alive ? "the cell's daemon is running" : "the cell is not on the network";
  el.querySelector(".name").textContent = cell.name || "";
  const st = el.querySelector(".state");
  st.textContent = cell.state || "?"; st.dataset.state = cell.state || "";
  st.title = cell.cause ? `cause: ${cell.cause}` : "";
  el.querySelector(".mode").textContent = cell.mode ? `mode ${cell.mode}` : "";
  const p = cell.progress || {}, phase = p.phase;
  // a job stripping a coating stack: which layer, which pass over it (1: the first; more: rework)
  const layer = p.layer ? ` · ${p.layer} (layer ${(p.layer_index ?? 0) + 1} of ${p.layers ?? "?"}), pass ${p.pass ?? 1}` : "";
  el.querySelector(".phase").textContent = phase ? `phase ${phase}${layer}` : "";
}

function renderProgress(cell) {
  const el = cards[cell.cell], p = cell.progress || {}, info = cell.job_info || {}, spec = info.spec || {};
  const job = el.querySelector(".job");
  job.replaceChildren();
  if (p.job || cell.job) {
    job.append("job ", h("b", {}, p.job || cell.job), " ", p.name || info.name || "");
    if (info.status) job.append(` · ${info.status}`);
    if (spec.work_order) job.append(" · work order ", h("b", { class: "work-order" }, spec.work_order));
    if (spec.part_serial) job.append(" · part ", h("b", { class: "part-serial" }, spec.part_serial));
    if (spec.notes) job.append(h("div", { class: "notes" }, spec.notes));
  } else job.append("no job loaded");
  const total = p.tiles || 0, done = p.tile || 0;
  el.querySelector(".fill").style.transform = `scaleX(${total ? (done / total).toFixed(4) : 0})`;  // no layout, no animation
  const counts = p.counts ? Object.entries(p.counts).map(([k, v]) => `${k.replace("_", " ")} ${v}`).join(", ") : "";
  el.querySelector(".ptext").textContent = total
    ? `tile ${done} of ${total}` + (p.eta_s !== undefined && done < total ? ` · ETA ${fmtDur(p.eta_s)}` : "") + (counts ? ` (${counts})` : "")
    : (p.phase && p.phase !== "idle" ? p.phase : "");
  // fields a job's progress carries beyond the documented ones (current layer, inspection results, ...)
  const extra = { ...(cell.status_extra || {}), ...Object.fromEntries(Object.entries(p).filter(([k]) => !KNOWN_PROGRESS.has(k))) };
  const box = el.querySelector(".extras");
  box.replaceChildren(Object.keys(extra).length ? kvTable(extra) : "");
}

function renderControls(cell) {
  const el = cards[cell.cell], id = cell.cell;
  const approval = el.querySelector(".approval");
  approval.hidden = !(cell.progress?.phase === "approval" && !cell.plan?.approved);
  const box = el.querySelector(".decisions");
  const doubt = cell.in_doubt || [];
  box.hidden = doubt.length === 0;
  const sig = JSON.stringify([doubt, cell.plan?.job, (cell.plan?.view?.tiles || []).length]);
  if (box.dataset.sig === sig) return;  // drawn already: buttons are not replaced under the operator's pointer
  box.dataset.sig = sig;
  box.replaceChildren();
  if (doubt.length) {
    box.append(h("b", {}, `${doubt.length} tile(s) in doubt after a stop: decide for each, on the plan or here.`));
    for (const seq of doubt) {
      const t = (cell.plan?.view?.tiles || []).find(x => Tiles.key(x) === seq) || { seq, id: "?", pass: "?" };
      box.append(h("span", { class: "doubt", "data-seq": seq }, Tiles.label(t), " ",
        h("button", { class: "go", "data-decide": "refire", onclick: e => decide(id, t, "refire", e.target) }, "Refire"), " ",
        h("button", { "data-decide": "skip", onclick: e => decide(id, t, "skip", e.target) }, "Skip")));
    }
  }
}

function decide(cellId, t, decision, button) {
  hidePopover();
  return send(cellId, "decide", { tile: Tiles.number(t), decision }, button);
}

// ---- the plan -------------------------------------------------------------------------------------------
function currentPass(cell) {
  const tiles = cell.plan?.view?.tiles || [];
  const open = tiles.filter(t => !["done", "skipped"].includes(Tiles.state(cell, t)));
  return open.length ? Math.min(...open.map(t => t.pass)) : Math.max(1, ...tiles.map(t => t.pass));
}

function renderPlan(cell) {
  const el = cards[cell.cell];
  const svg = el.querySelector(".planbox svg");
  svg.replaceChildren();
  const view = cell.plan?.view;
  const select = el.querySelector("select.pass");
  if (!view) { svg.setAttribute("viewBox", "0 0 100 30"); svg.append(Object.assign(s("text", { x: 50, y: 16, "text-anchor": "middle", "font-size": 4, fill: "#656d76" }), { textContent: cell.job ? "no plan yet" : "no job" })); select.hidden = true; return; }
  const [x0, y0, x1, y1] = view.bounds, w = x1 - x0;
  svg.setAttribute("viewBox", `${x0} ${y0} ${w} ${y1 - y0}`);
  svg.dataset.job = cell.plan.job || "";
  const sw = w / 500;
  for (const ring of view.outline) svg.append(s("polygon", { class: "outline", points: pts(ring), "stroke-width": 2 * sw }));
  for (const ring of view.holes) svg.append(s("polygon", { class: "hole", points: pts(ring), "stroke-width": sw }));
  const passes = view.passes || 1;
  if (passes > 1) {
    const keep = select.value;
    select.replaceChildren(h("option", { value: "" }, "current pass"), ...Array.from({ length: passes }, (_, i) => h("option", { value: i + 1 }, `pass ${i + 1}`)));
    select.value = keep; select.hidden = false;
  } else select.hidden = true;
  const pass = Number(select.value) || currentPass(cell);
  svg.dataset.pass = pass;
  const size = view.tiles.length ? Math.abs(view.tiles[0].poly[1][0] - view.tiles[0].poly[0][0]) + Math.abs(view.tiles[0].poly[1][1] - view.tiles[0].poly[0][1]) : 10;
  for (const t of view.tiles.filter(t => t.pass === pass)) {
    const g = s("g", { class: "tile", "data-seq": Tiles.key(t), "data-tile": t.id, "data-number": Tiles.number(t) });
    g.append(s("polygon", { class: "frame", points: pts(t.poly), "stroke-width": sw }),
             s("polygon", { class: "fill", points: pts(t.clip || t.poly) }));
    const label = s("text", { x: t.centre[0], y: t.centre[1], "font-size": size / 4, "text-anchor": "middle", "dominant-baseline": "middle" });
    label.textContent = Tiles.number(t);
    g.append(label);
    g.addEventListener("mousemove", e => showTooltip(e, cell.cell, t));
    g.addEventListener("mouseleave", hideTooltip);
    g.addEventListener("click", e => tileClicked(e, cell.cell, t));
    svg.append(g);
  }
  for (const k of view.keepouts) {
    const p = s("polygon", { class: "keepout", points: pts(k.poly), "stroke-width": 2 * sw, "stroke-dasharray": `${3 * sw} ${2 * sw}`, "data-keepout": k.id });
    p.append(Object.assign(s("title"), { textContent: `keep-out ${k.id}${k.reason ? ": " + k.reason : ""}` }));
    svg.append(p);
  }
  for (const r of view.rejected) {
    const [x, y] = r.at, d = size / 4;
    const g = s("g", { class: "rejected-marker", "data-tile": r.id });
    g.append(s("rect", { class: "rejected-tile", x: x - 2 * d, y: y - 2 * d, width: 4 * d, height: 4 * d, "stroke-width": sw }),
             s("path", { d: `M${x - d},${y - d}L${x + d},${y + d}M${x - d},${y + d}L${x + d},${y - d}`, stroke: "var(--rejected)", "stroke-width": size / 14 }));
    g.addEventListener("mousemove", e => showTooltipText(e, `${r.id}: rejected by the planner\n${r.reason}`));
    g.addEventListener("mouseleave", hideTooltip);
    svg.append(g);
  }
  colourTiles(cell);
}

function colourTiles(cell) {
  const el = cards[cell.cell];
  const svg = el.querySelector(".planbox svg");
  const view = cell.plan?.view;
  if (!view) return;
  const pass = Number(el.querySelector("select.pass").value) || currentPass(cell);
  if (String(pass) !== svg.dataset.pass) { renderPlan(cell); return; }
  const bySeq = new Map(view.tiles.map(t => [String(Tiles.key(t)), t]));
  for (const g of svg.querySelectorAll("g.tile")) {
    const t = bySeq.get(g.dataset.seq);
    const st = Tiles.state(cell, t);
    g.setAttribute("class", `tile state-${st}`);
    g.dataset.state = st;
  }
}

function tileInfo(cellId, t) {
  const cell = cells[cellId];
  const lines = [Tiles.label(t), `state: ${Tiles.state(cell, t).replace("_", " ")}`];
  if (t.row !== null && t.row !== undefined) lines.push(`row ${t.row}, column ${t.col}`);
  if (t.area_m2) lines.push(`area ${(t.area_m2 * 1e4).toFixed(1)} cm²`);
  if (t.focus_error_m !== undefined && t.focus_error_m !== null) lines.push(`focus error ${(t.focus_error_m * 1000).toFixed(2)} mm`);
  for (const k of ["recipe", "recipe_id", "layer"]) if (t[k] !== undefined) lines.push(`${k.replace("_", " ")}: ${fmtValue(t[k])}`);
  return lines.join("\n");
}
function showTooltip(e, cellId, t) { showTooltipText(e, tileInfo(cellId, t)); }
function showTooltipText(e, text) {
  const tip = document.getElementById("tooltip");
  tip.replaceChildren(...text.split("\n").map(l => h("div", {}, l)));
  tip.hidden = false;
  tip.style.left = `${e.clientX + 14}px`; tip.style.top = `${e.clientY + 14}px`;
}
function hideTooltip() { document.getElementById("tooltip").hidden = true; }

function tileClicked(e, cellId, t) {
  const cell = cells[cellId];
  if (Tiles.state(cell, t) !== "in_doubt") return;
  hideTooltip();
  const pop = document.getElementById("popover");
  pop.replaceChildren(
    h("b", {}, `Tile ${Tiles.label(t)} is in doubt`),
    h("div", {}, "It was firing when the cell stopped: it may have been fired. Fire it again, or skip it?"),
    h("div", { class: "buttons" },
      h("button", { class: "go", "data-decide": "refire", onclick: ev => decide(cellId, t, "refire", ev.target) }, "Refire"),
      h("button", { "data-decide": "skip", onclick: ev => decide(cellId, t, "skip", ev.target) }, "Skip"),
      h("button", { onclick: hidePopover }, "Cancel")));
  pop.dataset.cell = cellId; pop.dataset.seq = Tiles.key(t);
  pop.hidden = false;
  pop.style.left = `${Math.min(e.clientX + 10, window.innerWidth - 320)}px`; pop.style.top = `${e.clientY + 10}px`;
  e.stopPropagation();
}
function hidePopover() { document.getElementById("popover").hidden = true; }

// ---- interlocks, faults, events -------------------------------------------------------------------------------
function renderInterlocks(cell) {
  const box = cards[cell.cell].querySelector(".interlocks");
  box.replaceChildren();
  if (!cell.interlocks) { box.append(h("span", { class: "chip bad" }, "no interlock reading")); return; }
  for (const [name, ok] of Object.entries(cell.interlocks))
    box.append(h("span", { class: "chip" + (ok ? "" : " bad"), "data-input": name, "data-ok": ok ? "true" : "false" }, `${name.replace(/_/g, " ")} ${ok ? "OK" : "NOT OK"}`));
  if (cell.laser_enable !== null && cell.laser_enable !== undefined)
    box.append(h("span", { class: "chip" + (cell.laser_enable ? " bad" : ""), "data-input": "laser_enable" }, `laser enable ${cell.laser_enable ? "ON" : "off"}`));
}

function renderFaults(cell) {
  const box = cards[cell.cell].querySelector(".faults");
  box.replaceChildren();
  const faults = (cell.faults || []).slice().reverse().slice(0, 10);
  if (!faults.length) { if (cell.last_fault) box.append(h("div", {}, `last fault: ${cell.last_fault}`)); return; }
  box.append(h("h3", {}, "Faults"), h("table", {},
    h("tr", {}, ["time", "cause", "detail", "reaction", "state", "tile"].map(c => h("th", {}, c))),
    faults.map(f => h("tr", { class: "fault" }, h("td", {}, fmtTime(f.ts)), h("td", {}, f.cause), h("td", {}, f.detail),
      h("td", { class: "reaction" }, f.reaction), h("td", {}, `${f.state_before || ""} → ${f.state_after || ""}`),
      h("td", {}, f.tile ?? "")))));
}

function eventText(e) {
  switch (e.kind) {
    case "command": return `${e.operator}: ${e.command} → ${e.ok ? "ok" : "refused"}: ${e.message}`;
    case "fault": return `fault ${e.cause}: ${e.detail} → ${e.reaction}`;
    default: return `${e.kind}: ${e.message || ""}${e.tiles ? " (tiles " + e.tiles.join(", ") + ")" : ""}`;
  }
}
const SHOW_EVENTS = 40;
function renderEvents(cell) {
  // newest first; only the entries not drawn yet are made (the model keeps the last 60)
  const ol = cards[cell.cell].querySelector(".events ol");
  const events = cell.events || [];
  const drawn = ol.firstChild ? ol.firstChild._event : null;
  let start = drawn ? events.lastIndexOf(drawn) + 1 : 0;
  if (drawn && start === 0) { ol.replaceChildren(); start = 0; }  // a new snapshot: draw afresh
  start = Math.max(start, events.length - SHOW_EVENTS);
  for (const e of events.slice(start)) {
    const li = h("li", { class: `ev-${e.kind}` + (e.kind === "command" && !e.ok ? " refused" : "") }, h("span", { class: "time" }, fmtTime(e.ts)), eventText(e));
    li._event = e;
    ol.prepend(li);
  }
  while (ol.childNodes.length > SHOW_EVENTS) ol.lastChild.remove();
}

// ---- the journal -------------------------------------------------------------------------------------------------
async function loadJobs(cellId) {
  const box = cards[cellId].querySelector(".jobs");
  const r = await api(`/api/cells/${encodeURIComponent(cellId)}/journal?limit=50`);
  box.replaceChildren();
  if (!r.ok) { box.append(h("div", { class: "answer refused" }, r.error)); return; }
  box.append(h("table", {}, h("tr", {}, ["job", "name", "status", "created", "tiles", ""].map(c => h("th", {}, c))),
    r.jobs.map(j => h("tr", { "data-job": j.id }, h("td", {}, j.id), h("td", {}, j.name), h("td", {}, j.status),
      h("td", {}, fmtDate(j.created)), h("td", {}, Object.entries(j.tiles || {}).map(([k, v]) => `${k} ${v}`).join(", ")),
      h("td", {}, h("button", { onclick: () => loadHistory(cellId, j.id) }, "history"), " ",
        h("button", { onclick: e => send(cellId, "resume", { job: j.id }, e.target) }, "resume"))))));
}

async function loadHistory(cellId, job, after = 0) {
  const box = cards[cellId].querySelector(".history");
  const r = await api(`/api/cells/${encodeURIComponent(cellId)}/journal/${encodeURIComponent(job)}?after=${after}&limit=500`);
  if (!r.ok) { box.replaceChildren(h("div", { class: "answer refused" }, r.error)); return; }
  let table = box.querySelector("table");
  if (!after || !table) {
    const spec = r.job.spec || {};
    table = h("table", {}, h("tr", {}, ["time", "kind", "what"].map(c => h("th", {}, c))));
    box.replaceChildren(h("h3", {}, `Job ${r.job.id} “${r.job.name}”: ${r.job.status}`),
      kvTable(Object.fromEntries(Object.entries({ work_order: spec.work_order, part_serial: spec.part_serial, notes: spec.notes, tiles: r.tiles }).filter(([, v]) => v))),
      table);
  }
  for (const e of r.events) table.append(h("tr", {}, h("td", { class: "time" }, fmtDate(e.ts)), h("td", {}, e.kind), h("td", {}, e.message)));
  box.querySelector("button.more")?.remove();
  if (r.next_after) box.append(h("button", { class: "more", onclick: () => loadHistory(cellId, job, r.next_after) }, "more"));
}

window.cellctlHmi.apply = apply;
document.addEventListener("click", e => { const pop = document.getElementById("popover"); if (!pop.hidden && !pop.contains(e.target)) hidePopover(); });
setupLogin();
connect();
