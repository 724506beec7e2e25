// PIPG expert console (plain JS, no build step).
//
// URL: /?session=<id>&token=<expert token>
// The page first checks its token with the service; only then does it embed the
// session's viser scene (proxied by the service behind a single-use scene ticket,
// docs/console.md), play the headset's
// first-person and ultrasound videos relayed by the backend over WebRTC, lists the
// targets with Approve / Reject, and shows the registration progress and the audit
// history. Everything goes through the service's REST API with the expert token
// (docs/protocol.md); the backend is the only source of truth, so the viser panel and
// this page agree after the next poll.
"use strict";

// Plane -> {title, marker, expected_view}, from the service's GET /api/spec: read before the first target
// list is drawn, so that the page holds no copy of its own.
const planeSpecs = {};
const ROLES = ["fpv", "ultrasound"];
// The service's limit on an override or rejection reason (backend.quality.MAX_OVERRIDE_REASON).
const MAX_REASON = 500;
const POLL_MS = 1000;
const AUDIT_POLL_MS = 2000;

// ------------------------------------------------------------------ parameters

// The token arrives in the URL (a local demo's trade-off, see docs/console.md). Keep it
// for this tab only and take it out of the address bar and the history at once.
const params = new URLSearchParams(location.search);
const stored = JSON.parse(sessionStorage.getItem("pipg") || "{}");
const cfg = {
  session: params.get("session") || stored.session,
  token: params.get("token") || stored.token,
};
if (params.has("token")) {
  sessionStorage.setItem("pipg", JSON.stringify(cfg));
  params.delete("token");
  const rest = params.toString();
  history.replaceState(null, "", location.pathname + (rest ? "?" + rest : ""));
}

const $ = (id) => document.getElementById(id);
const state = {
  session: null,
  registrationId: null,
  quality: null, // the shown registration's quality check (GET .../targets); ok false: low-confidence
  targets: [],
  auditCount: -1,
  pc: null,
  connecting: false,
  video: { fpv: { frames: 0, fps: 0 }, ultrasound: { frames: 0, fps: 0 } },
  busy: new Set(),
  selected: null, // the plane this viewer selected (here or in the 3D scene)
  viewer: null, // the embedded scene's viewer: {id, selected, adjusted} as its panel publishes them
  online: true, // the service answered the last poll: actions are disabled while it does not
  sceneStale: false, // the service was unreachable: embed the scene again with a fresh ticket
};
// Read by the browser test (tests/console/browser_flow.py).
window.pipg = state;

function escapeHtml(s) {
  return String(s ?? "").replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
}

function toast(text, error = false) {
  const el = document.createElement("div");
  el.className = "toast" + (error ? " error" : "");
  el.textContent = text;
  $("toasts").appendChild(el);
  setTimeout(() => el.remove(), error ? 9000 : 4500);
}

async function api(path, options = {}) {
  const r = await fetch(path, {
    ...options,
    headers: {
      Authorization: `Bearer ${cfg.token}`,
      "X-PIPG-Client": "expert-page", // named in the audit log (docs/protocol.md)
      "Content-Type": "application/json",
      ...(options.headers || {}),
    },
  });
  const text = await r.text();
  let body = null;
  try { body = text ? JSON.parse(text) : null; } catch (_) { body = text; }
  if (!r.ok) {
    let detail = body && body.detail !== undefined ? body.detail : text;
    if (Array.isArray(detail)) detail = detail.map((d) => d.msg || JSON.stringify(d)).join("; ");
    const err = new Error(`${r.status}: ${detail}`);
    err.status = r.status;
    throw err;
  }
  return body;
}
const sessionPath = () => `/api/sessions/${cfg.session}`;

// ------------------------------------------------------------------ scene

// The scene's websocket cannot carry the bearer token: trade it for a single-use ticket
// (POST .../scene/tickets) and put only the ticket in the URL that the viser client opens.
// Called only once the token has been accepted, and again after the service was unreachable
// (the viser client's own reconnection would present its spent ticket).
async function embedScene() {
  try {
    const t = await api(`${sessionPath()}/scene/tickets`, { method: "POST" });
    const ws = `${location.protocol === "https:" ? "wss:" : "ws:"}//${location.host}${t.websocket}`;
    $("scene").src = `${t.client}?websocket=${encodeURIComponent(ws)}&hideViserLogo`;
    $("scene-error").hidden = true;
    state.sceneStale = false;
  } catch (e) {
    $("scene-error").textContent = `The 3D scene is not available (${e.message}).`;
    $("scene-error").hidden = false;
  }
}

// ------------------------------------------------------------------ session, registration

function renderSession(s) {
  state.session = s;
  $("session-label").textContent = `session ${s.id.slice(0, 8)}${s.label ? " · " + s.label : ""}`;
  const h = s.headset || {};
  const pill = $("headset-status");
  const lost = !h.connected && h.connection_state === "lost"; // its heartbeat stopped: approvals wait for it
  pill.textContent = h.connected ? `headset: connected${h.client ? " (" + h.client + ")" : ""}`
    : lost ? "headset: connection lost — approvals are queued" : "headset: not connected";
  pill.className = "pill " + (h.connected ? "pill-on" : lost ? "pill-lost" : "pill-off");
  state.headsetConnected = !!h.connected;
  $("banner-headset").hidden = !lost;
  $("banner-headset-since").textContent = lost && h.lost_at ? `at ${clock(h.lost_at)}` : "";
  const captures = s.captures || [];
  $("sim-banner").hidden = !(captures.length && captures[captures.length - 1].simulation);

  const jobs = (s.jobs || []).filter((j) => j.kind === "registration");
  const job = jobs[jobs.length - 1];
  const bar = $("registration-bar");
  const text = $("registration-text");
  bar.classList.remove("done", "failed");
  if (!job) {
    text.textContent = captures.length ? "Capture received; registration not started." : "Waiting for the headset's capture…";
    bar.style.width = "0";
  } else if (job.state === "queued" || job.state === "running") {
    const stage = (job.stage || job.state).replace(/_/g, " ");
    text.textContent = `Registering… ${stage} (${Math.round(100 * job.fraction)} %)`;
    bar.style.width = `${100 * job.fraction}%`;
  } else if (job.state === "done") {
    const took = job.finished_at && job.started_at ? ` in ${(job.finished_at - job.started_at).toFixed(1)} s` : "";
    text.textContent = `Registered${took}.`;
    bar.style.width = "100%";
    bar.classList.add("done");
  } else {
    text.textContent = `Registration ${job.state}${job.error ? ": " + job.error : ""}`;
    bar.style.width = "100%";
    bar.classList.add("failed");
  }
  $("rerun").disabled = !captures.length || (job && (job.state === "queued" || job.state === "running"));

  const regs = s.registrations || [];
  const reg = regs[regs.length - 1];
  if (reg) {
    const sm = reg.summary || {};
    const parts = [];
    if (sm.posture) parts.push(`posture ${sm.posture.replace(/_/g, " ")}`);
    if (sm.body_model) parts.push(`body model ${sm.body_model}`);
    if (sm.planes) parts.push(`${sm.planes.length} planes`);
    const q = reg.quality;
    if (q) parts.push(!q.ok ? "quality check FAILED" : q.assessed ? "quality check passed" : "quality not assessed");
    $("registration-summary").textContent = parts.join(" · ");
  }
  renderNewerCapture(s, job);
  if (h.connected && !state.pc && !state.connecting) connectVideo();
}

const clock = (t) => new Date(t * 1000).toLocaleTimeString([], { hour12: false });

// After the headset restarts and uploads again, the targets shown are the previous capture's: say so,
// and offer to register the new one (unless a registration is already under way).
function renderNewerCapture(s, job) {
  const captures = s.captures || [];
  const latest = captures[captures.length - 1];
  const registered = new Set((s.registrations || []).map((r) => r.capture_id));
  const running = job && (job.state === "queued" || job.state === "running");
  const waiting = !!(latest && (s.registrations || []).length && !registered.has(latest.id) && !running);
  state.newerCapture = waiting ? latest.id : null;
  $("banner-newer").hidden = !waiting;
  if (waiting) $("banner-newer-detail").textContent = `the headset uploaded capture ${latest.id.slice(0, 8)} at ${clock(latest.created_at)}.`;
  $("register-newer").disabled = !state.online;
}

$("register-newer").addEventListener("click", async () => {
  const capture = state.newerCapture;
  if (!capture) return;
  $("register-newer").disabled = true;
  try {
    const job = await api(`${sessionPath()}/registrations`, { method: "POST", body: JSON.stringify({ capture_id: capture }) });
    toast(`Registering the new capture (job ${job.job_id.slice(0, 8)})`);
  } catch (e) {
    toast(`Registration refused (${e.message})`, true);
  }
  pollSession();
});

// Whether the service answers: while it does not, every action is disabled and a banner says why.
function setOnline(online, detail = "") {
  if (state.online === online && !detail) return;
  state.online = online;
  $("banner-offline").hidden = online;
  if (detail) $("banner-offline-detail").textContent = detail;
  $("rerun").disabled = !online || $("rerun").disabled;
  $("register-newer").disabled = !online;
  renderTargetCard();
  if ($("decision").open) checkReason();
}

async function pollSession() {
  try {
    const s = await api(sessionPath());
    setOnline(true);
    renderSession(s);
    if (state.sceneStale) embedScene();
  } catch (e) {
    if (e.status === 401 || e.status === 403 || e.status === 404) {
      // The token was revoked or the session deleted while the page was open.
      showSignIn(`The service refused this page's token (${escapeHtml(e.message)}): nothing more can be done with it here.`);
      return;
    }
    $("headset-status").textContent = "service unreachable";
    $("headset-status").className = "pill pill-lost";
    if (e.status === undefined) state.sceneStale = true; // no answer at all: the scene's link dropped too
    setOnline(false, e.status === undefined ? "no answer; retrying every second…" : `it answers ${escapeHtml(e.message)}; retrying…`);
  }
}

// ------------------------------------------------------------------ targets

const STATE_MARKS = { proposed: "?", approved: "✓", rejected: "✗" };

function stateCell(t) {
  const a = t.approval;
  let sub = "";
  // "on headset" only while it is there to show it: after a drop the approval was delivered, no more.
  const delivered = state.headsetConnected ? "on headset" : "delivered · headset offline";
  if (t.state === "approved" && a) sub = (a.adjusted ? "adjusted · " : "") + (a.override ? "override · " : "") + (a.acked_at ? delivered : "sending…");
  if (t.state === "rejected" && t.reason) sub = t.reason;
  return `<span class="state state-${t.state}">${t.state}</span>${sub ? ` <span class="sub">${escapeHtml(sub)}</span>` : ""}`;
}

function lowConfidence() {
  return !!(state.quality && state.quality.ok === false);
}

function renderQuality(quality) {
  state.quality = quality || null;
  const low = lowConfidence();
  const banner = $("quality-banner");
  banner.hidden = !low;
  const html = low ? (quality.reasons || []).map((r) => `<li>${escapeHtml(r)}</li>`).join("") : "";
  if ($("quality-reasons").dataset.html !== html) {
    $("quality-reasons").innerHTML = html;
    $("quality-reasons").dataset.html = html;
  }
}

const planeInfo = (plane) => planeSpecs[plane] || {};
const selectedTarget = () => state.targets.find((t) => t.plane === state.selected) || null;

function renderTargets(doc) {
  const targets = doc.targets || [];
  state.registrationId = doc.registration_id;
  state.targets = targets;
  if ("quality" in doc) renderQuality(doc.quality);
  if (state.selected && !targets.some((t) => t.plane === state.selected)) state.selected = null;
  $("targets-empty").hidden = targets.length > 0;
  $("targets").hidden = targets.length === 0;
  const approved = targets.filter((t) => t.state === "approved").length;
  $("targets-count").textContent = targets.length ? `${approved}/${targets.length} approved` : "";
  // A row selects its target (click, Enter or the arrow keys); the one set of actions is the card above.
  const rows = targets.map((t) => {
    const sel = t.plane === state.selected;
    return `<tr data-plane="${escapeHtml(t.plane)}" data-state="${escapeHtml(t.state)}" tabindex="0"
      class="${sel ? "selected" : ""}" aria-selected="${sel}" title="${escapeHtml(t.rule || "")}">
      <td><span class="plane-name">${escapeHtml(t.plane)}</span><span class="plane-title">${escapeHtml(planeInfo(t.plane).title || t.landmark || "")}</span></td>
      <td class="state-cell">${stateCell(t)}</td></tr>`;
  });
  const html = rows.join("");
  const tbody = $("targets").querySelector("tbody");
  if (tbody.dataset.html !== html) {
    tbody.innerHTML = html;
    tbody.dataset.html = html;
  }
  renderTargetCard();
}

// The selected target: what it is, where the marker points, what the image should show, and its actions.
function renderTargetCard() {
  const t = selectedTarget();
  $("target-none").hidden = !!t;
  $("target-details").hidden = !t;
  for (const id of ["approve", "reject"]) $(id).dataset.plane = t ? t.plane : "";
  if (!t) return;
  const info = planeInfo(t.plane);
  const badge = $("target-badge");
  badge.className = `badge badge-${t.state}`;
  badge.textContent = `${STATE_MARKS[t.state] || ""} ${t.state}`;
  $("target-title").textContent = info.title || t.plane;
  $("target-plane").innerHTML = `${escapeHtml(t.plane)} · ${stateCell(t)}`;
  $("target-rule").textContent = t.rule || "—";
  $("target-marker").textContent = info.marker || "—";
  $("target-view").textContent = info.expected_view || "—";
  const card = $("target-refcard");
  if (card.dataset.plane !== t.plane) {
    card.innerHTML = window.pipgReferenceCard ? window.pipgReferenceCard(t.plane, info.marker) : "";
    card.dataset.plane = t.plane;
  }
  $("target-ref").hidden = !card.innerHTML;
  const busy = state.busy.has(t.plane);
  const offline = !state.online;
  const override = lowConfidence();
  const adj = adjustmentFor(t);
  const adjInfo = $("target-adjusted");
  adjInfo.hidden = !adj;
  if (adj) {
    adjInfo.textContent = `Adjusted in the 3D scene: moved ${(100 * adj.distance_m).toFixed(1)} cm, turned ${adj.angle_deg.toFixed(0)}° from the proposal`
      + (adj.within_limit ? "." : ` — beyond the ${(100 * adj.limit_m).toFixed(0)} cm limit: it cannot be approved.`);
    adjInfo.classList.toggle("error", !adj.within_limit);
  }
  const approve = $("approve");
  approve.textContent = adj ? "Approve adjusted pose…" : "Approve…";
  approve.disabled = busy || offline || (adj ? !adj.within_limit : t.state === "approved");
  approve.classList.toggle("override", override);
  approve.title = offline ? "the service is unreachable" : override ? "low-confidence registration: asks for the reason of the override" : "";
  $("reject").disabled = busy || offline || t.state === "rejected";
  $("reject").title = offline ? "the service is unreachable" : "";
}

// Select a target here; from the page (not from the scene itself) the scene's viewer follows and frames it.
function select(plane, from = "page") {
  if (!state.targets.some((t) => t.plane === plane)) return;
  state.selected = plane;
  renderTargets({ registration_id: state.registrationId, targets: state.targets });
  if (from === "page") sceneSelect(plane);
}

// ---- the link with the embedded scene's viewer (docs/console.md, "One viewer, one page").
// The viewer's panel publishes its id, its selection and its adjusted pose in a tag of the scene's
// document (the same origin as this page); the page's own selection goes to that viewer through the
// service, which passes it to the 3D console.

async function sceneSelect(plane) {
  const v = state.viewer;
  if (!v || v.selected === plane) return;
  try {
    await api(`${sessionPath()}/scene/viewers/${encodeURIComponent(v.id)}/select`, { method: "POST", body: JSON.stringify({ plane }) });
  } catch (e) {
    if (e.status !== 404) toast(`The 3D scene did not follow the selection (${e.message})`, true);
  }
}

function readViewerTag() {
  let tag = null;
  try {
    const doc = $("scene").contentDocument;
    tag = doc && doc.querySelector("[data-pipg-viewer]");
  } catch (_) { /* not loaded yet */ }
  if (!tag) { state.viewer = null; return; }
  let adjusted = null;
  try { adjusted = tag.dataset.pipgAdjusted ? JSON.parse(tag.dataset.pipgAdjusted) : null; } catch (_) { adjusted = null; }
  const v = { id: tag.dataset.pipgViewer, selected: tag.dataset.pipgSelected || null, adjusted };
  const before = state.viewer;
  state.viewer = v;
  const newViewer = !before || before.id !== v.id;
  if (newViewer && state.selected && v.selected !== state.selected) {
    sceneSelect(state.selected); // a reconnected scene: give it this page's selection
  } else if (v.selected && v.selected !== state.selected && (newViewer || v.selected !== before.selected)) {
    select(v.selected, "scene"); // selected in the scene: the page follows
  }
  if (JSON.stringify(adjusted) !== JSON.stringify(before && before.adjusted)) renderTargetCard();
}

// The selected target's adjusted pose in the scene, if the viewer has one that differs from what is approved.
function adjustmentFor(t) {
  const a = state.viewer && state.viewer.adjusted;
  if (!t || !a || a.plane !== t.plane) return null;
  const approved = t.approval && t.approval.T_world_probe;
  if (t.state === "approved" && approved && approved.flat().every((x, i) => Math.abs(x - a.T_world_probe.flat()[i]) < 1e-6)) return null;
  return a;
}

$("targets").addEventListener("click", (ev) => {
  const row = ev.target.closest("tr[data-plane]");
  if (row) select(row.dataset.plane);
});
$("targets").addEventListener("keydown", (ev) => {
  const row = ev.target.closest("tr[data-plane]");
  if (!row) return;
  const rows = [...$("targets").querySelectorAll("tbody tr[data-plane]")];
  const i = rows.indexOf(row);
  const next = ev.key === "ArrowDown" ? rows[i + 1] : ev.key === "ArrowUp" ? rows[i - 1] : ev.key === "Enter" || ev.key === " " ? row : null;
  if (!next) return;
  ev.preventDefault();
  select(next.dataset.plane);
  const focused = $("targets").querySelector(`tr[data-plane="${CSS.escape(next.dataset.plane)}"]`);
  if (focused) focused.focus();
});

async function pollTargets() {
  try {
    renderTargets(await api(`${sessionPath()}/targets`));
  } catch (_) { /* shown by pollSession */ }
}

// ---- the decision dialog: approval confirms what is approved; a rejection and an override say why.

let pendingDecision = null; // {action, plane, needsReason}

function fact(term, text) {
  return `<dt>${escapeHtml(term)}</dt><dd>${escapeHtml(text || "—")}</dd>`;
}

function openDecision(action, plane) {
  const t = state.targets.find((x) => x.plane === plane);
  if (!t) return;
  const info = planeInfo(plane);
  const override = action === "approve" && lowConfidence();
  const needsReason = action === "reject" || override;
  const adj = action === "approve" ? adjustmentFor(t) : null;
  pendingDecision = { action, plane, needsReason, pose: adj ? adj.T_world_probe : null };
  const what = action === "approve" ? (adj ? "Approve the adjusted pose of" : "Approve") : "Reject";
  $("decision-title").textContent = `${what} ${plane} — ${info.title || plane}?`;
  const warning = $("decision-warning");
  warning.hidden = !override;
  warning.innerHTML = override
    ? `<strong>Low-confidence registration — check before approving:</strong><ul>${(state.quality.reasons || []).map((r) => `<li>${escapeHtml(r)}</li>`).join("")}</ul>`
    : "";
  $("decision-facts").innerHTML = fact("Rule", t.rule) + fact("Marker", info.marker) + fact("Expected view", info.expected_view)
    + (adj ? fact("Pose", `adjusted in the 3D scene: moved ${(100 * adj.distance_m).toFixed(1)} cm, turned ${adj.angle_deg.toFixed(0)}° from the proposal`) : "")
    + (action === "approve" ? fact("Then", "the pose is sent to the headset's overlay") : fact("Then", "the target is not shown to the operator (withdrawn if it was sent)"));
  $("decision-refcard").innerHTML = window.pipgReferenceCard ? window.pipgReferenceCard(plane, info.marker) : "";
  const reason = $("decision-reason");
  reason.value = "";
  reason.hidden = !needsReason;
  $("decision-reason-label").hidden = !needsReason;
  $("decision-reason-label").textContent = override
    ? `Why approve anyway? (recorded in the audit log, at most ${MAX_REASON} characters)`
    : `Why reject it? (recorded in the audit log, at most ${MAX_REASON} characters)`;
  const confirm = $("decision-confirm");
  confirm.textContent = action === "approve" ? (override ? "Approve anyway (override)" : "Approve and send to the headset") : "Reject";
  confirm.className = "btn " + (action === "approve" ? "btn-approve" + (override ? " override" : "") : "btn-danger");
  checkReason();
  $("decision").showModal();
  (needsReason ? reason : confirm).focus();
}

// A reason is required where one is asked for, and the service takes at most MAX_REASON characters.
function checkReason() {
  const d = pendingDecision;
  const n = $("decision-reason").value.trim().length;
  const count = $("decision-count");
  count.hidden = !(d && d.needsReason);
  const over = n > MAX_REASON;
  count.textContent = over ? `${n} characters: at most ${MAX_REASON}` : n ? `${n} of ${MAX_REASON} characters` : "a reason is required";
  count.classList.toggle("error", over);
  $("decision-confirm").disabled = !state.online || (d && d.needsReason && (n === 0 || over));
}

$("decision-reason").addEventListener("input", checkReason);
$("decision-cancel").addEventListener("click", () => $("decision").close("cancel"));
$("decision").addEventListener("close", () => { if ($("decision").returnValue !== "confirm") pendingDecision = null; });
$("decision-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const d = pendingDecision;
  checkReason();
  if (!d || $("decision-confirm").disabled) return;
  const reason = $("decision-reason").value.trim();
  pendingDecision = null;
  $("decision").close("confirm");
  decide(d.action, d.plane, d.needsReason ? reason : null, d.pose);
});

for (const id of ["approve", "reject"]) {
  $(id).addEventListener("click", () => {
    if (!$(id).disabled && $(id).dataset.plane) openDecision($(id).dataset.action, $(id).dataset.plane);
  });
}

async function decide(action, plane, reason, pose = null) {
  const body = state.registrationId ? { registration_id: state.registrationId } : {};
  if (action === "approve" && pose) body.T_world_probe = pose;
  if (action === "approve" && lowConfidence()) Object.assign(body, { override: true, override_reason: reason });
  if (action === "reject" && reason) body.reason = reason;
  state.busy.add(plane);
  renderTargetCard();
  try {
    const payload = Object.keys(body).length ? JSON.stringify(body) : undefined;
    const out = await api(`${sessionPath()}/targets/${encodeURIComponent(plane)}/${action}`, { method: "POST", body: payload });
    if (action === "approve") {
      const how = out.approval && out.approval.override ? " (override recorded)" : "";
      const adjusted = pose ? " (adjusted pose)" : "";
      toast(out.created === false ? `${plane}: already approved` : `${plane} approved${adjusted}${how} — ${out.sent ? "sent to the headset" : "the headset gets it when it connects"}`);
    } else {
      toast(out.changed === false ? `${plane}: already rejected` : `${plane} rejected${out.withdrawn ? " — withdrawn from the headset" : ""}`);
    }
  } catch (e) {
    toast(`${plane}: ${action} refused (${e.message})`, true);
  } finally {
    state.busy.delete(plane);
    await pollTargets();
    await pollAudit();
  }
}

$("rerun").addEventListener("click", async () => {
  $("rerun").disabled = true;
  try {
    const job = await api(`${sessionPath()}/registrations`, { method: "POST" });
    toast(`Registration queued (job ${job.job_id.slice(0, 8)})`);
  } catch (e) {
    toast(`Re-run refused (${e.message})`, true);
  }
  pollSession();
});

// ------------------------------------------------------------------ audit

const ACTIONS = {
  session_created: "session created",
  capture_uploaded: "capture uploaded",
  registration_stored: "registration stored",
  approve: "approved",
  reject: "rejected",
  approval_acked: "received by the headset",
  withdrawal_acked: "withdrawal received by the headset",
  session_deleted: "session deleted",
};

function renderAudit(entries) {
  if (entries.length === state.auditCount) return;
  state.auditCount = entries.length;
  const items = entries.slice().reverse().map((e) => {
    const t = new Date(e.time * 1000).toLocaleTimeString([], { hour12: false });
    const d = e.details || {};
    let extra = "";
    if (e.action === "approve" && d.adjusted) extra = " (adjusted pose)";
    if (e.action === "approve" && d.override) extra += ` — OVERRIDE of a low-confidence registration: ${d.override_reason}`;
    if (e.action === "reject" && d.reason) extra = `: ${d.reason}`;
    const what = ACTIONS[e.action] || e.action.replace(/_/g, " ");
    const plane = e.plane ? `<b>${escapeHtml(e.plane)}</b> ` : "";
    // The person (a named token's holder), their role, and the program they used.
    const name = e.actor_name && e.actor_name !== e.actor ? `${e.actor_name}, ${e.actor}` : e.actor;
    const client = e.client || d.client;
    const who = client ? `${name} (${client})` : name;
    return `<li data-action="${escapeHtml(e.action)}"><time>${t}</time><span>${plane}${escapeHtml(what + extra)} <span class="who">· ${escapeHtml(who)}</span></span></li>`;
  });
  $("audit").innerHTML = items.join("") || '<li class="muted">Nothing yet.</li>';
}

async function pollAudit() {
  try {
    const doc = await api(`${sessionPath()}/audit`);
    renderAudit(doc.entries || []);
  } catch (_) { /* shown by pollSession */ }
}

// ------------------------------------------------------------------ video (WebRTC, non-trickle)

function waitIceComplete(pc, timeoutMs) {
  if (pc.iceGatheringState === "complete") return Promise.resolve();
  return new Promise((resolve) => {
    const done = () => { if (pc.iceGatheringState === "complete") { pc.removeEventListener("icegatheringstatechange", done); resolve(); } };
    pc.addEventListener("icegatheringstatechange", done);
    setTimeout(resolve, timeoutMs); // send what we have rather than hang
  });
}

function sampleFrames() {
  // Decoded frames per video (getVideoPlaybackQuality), and fps over the last 2 s.
  const now = performance.now();
  for (const role of ROLES) {
    const v = $(`video-${role}`);
    const s = state.video[role];
    const q = v.getVideoPlaybackQuality ? v.getVideoPlaybackQuality() : null;
    s.frames = q ? q.totalVideoFrames : 0;
    s.time = v.currentTime;
    s.samples = (s.samples || []).concat([[now, s.frames]]).filter(([t]) => now - t <= 2000);
    const [t0, f0] = s.samples[0];
    s.fps = now > t0 ? (1000 * (s.frames - f0)) / (now - t0) : 0;
  }
}

// A frozen video keeps its last frame: within 2 s of the last new frame it says so over the picture.
const VIDEO_LOST_MS = 1000;

let lastTick = null;

function renderVideoStats() {
  sampleFrames();
  const now = performance.now();
  // How late this tick is (it should come every 250 ms): a page whose main thread is starved (software
  // WebGL on a loaded machine) runs its timers late, and the overlay can come no sooner than a tick.
  const tickGap = lastTick === null ? 0 : now - lastTick;
  lastTick = now;
  for (const role of ROLES) {
    const s = state.video[role];
    const v = $(`video-${role}`);
    if (s.frames !== s.lastFrames) { s.lastFrames = s.frames; s.lastAdvance = now; s.lostAt = null; }
    s.lost = s.frames > 0 && now - s.lastAdvance > VIDEO_LOST_MS;
    if (s.lost && !s.lostAt) { s.lostAt = now; s.lostTickGap = tickGap; } // read by the browser test
    const overlay = $(`${role}-lost`);
    overlay.hidden = !s.lost;
    if (s.lost) {
      overlay.textContent = `Video lost — no new frame for ${((now - s.lastAdvance) / 1000).toFixed(0)} s` +
        (state.headsetConnected ? "" : " (headset disconnected)");
    }
    $(`${role}-stat`).textContent = s.frames
      ? `${s.fps.toFixed(0)} fps · ${v.videoWidth}×${v.videoHeight}`
      : state.pc ? "connecting…" : "waiting…";
  }
}

async function connectVideo() {
  state.connecting = true;
  const pc = new RTCPeerConnection({ iceServers: [] });
  try {
    const transceivers = ROLES.map(() => pc.addTransceiver("video", { direction: "recvonly" }));
    await pc.setLocalDescription(await pc.createOffer());
    await waitIceComplete(pc, 4000);
    const answer = await api(`${sessionPath()}/webrtc/expert`, {
      method: "POST",
      body: JSON.stringify({ sdp: pc.localDescription.sdp, type: pc.localDescription.type }),
    });
    await pc.setRemoteDescription({ type: answer.type, sdp: answer.sdp });
    const roles = answer.tracks || ROLES;
    transceivers.forEach((t, i) => {
      const role = roles[i];
      if (!role) return;
      const video = $(`video-${role}`);
      video.srcObject = new MediaStream([t.receiver.track]);
      video.play().catch(() => {});
    });
    pc.addEventListener("connectionstatechange", () => {
      // "disconnected" may recover by itself; "failed" and "closed" do not: reconnect then.
      if (["failed", "closed"].includes(pc.connectionState) && state.pc === pc) {
        state.pc = null;
        pc.close();
      }
    });
    state.pc = pc;
  } catch (e) {
    pc.close();
    if (e.status !== 409) toast(`Video: ${e.message}`, true); // 409: the headset is not streaming yet
  } finally {
    state.connecting = false;
  }
}

// ------------------------------------------------------------------ layout: tabs, enlarged videos

function showTab(name) {
  for (const t of ["targets", "history"]) {
    $(`tab-${t}`).setAttribute("aria-selected", String(t === name));
    $(`panel-${t}`).hidden = t !== name;
  }
}
$("tab-targets").addEventListener("click", () => showTab("targets"));
$("tab-history").addEventListener("click", () => showTab("history"));

// A video enlarged over the page (the expert reads the ultrasound image, or the novice's hands); Esc,
// the button again or a click beside it shrinks it back.
function enlarge(role) {
  const current = document.querySelector(".video-panel.enlarged");
  if (current) current.classList.remove("enlarged");
  const panel = role && (!current || current.querySelector("video").dataset.role !== role) ? $(`video-${role}`).closest(".video-panel") : null;
  if (panel) panel.classList.add("enlarged");
  $("video-backdrop").hidden = !panel;
  for (const b of document.querySelectorAll("button.enlarge")) {
    const on = panel && b.dataset.video === role;
    b.textContent = on ? "✕" : "⤢";
    b.setAttribute("aria-label", on ? "shrink the video" : "enlarge the video");
  }
}
for (const b of document.querySelectorAll("button.enlarge")) b.addEventListener("click", () => enlarge(b.dataset.video));
$("video-backdrop").addEventListener("click", () => enlarge(null));
document.addEventListener("keydown", (ev) => { if (ev.key === "Escape" && !$("decision").open) enlarge(null); });

// ------------------------------------------------------------------ start

// The sign-in state: no dashboard at all (an idle-looking dashboard behind an error misleads), the
// reason, and a form for the session and the expert token (kept in this tab's sessionStorage only).
let polling = [];
function showSignIn(html) {
  for (const id of polling) clearInterval(id);
  polling = [];
  if (state.pc) { state.pc.close(); state.pc = null; }
  $("dashboard").hidden = true;
  $("banners").hidden = true;
  $("quality-banner").hidden = true;
  $("signin").hidden = false;
  const el = $("setup-error");
  el.innerHTML = html;
  el.hidden = !html;
  if (cfg.session) $("signin-session").value = cfg.session;
  document.title = "PIPG — sign in";
}

$("signin-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const session = $("signin-session").value.trim();
  const token = $("signin-token").value.trim();
  if (!session || !token) return;
  sessionStorage.setItem("pipg", JSON.stringify({ session, token }));
  location.replace(`${location.pathname}?session=${encodeURIComponent(session)}`);
});

// The token is checked first, with a call that only the session's expert token may make (the
// audit log; the session itself also answers the headset token). Nothing of the session, and no
// scene, is shown before the service accepts it. Refused: the sign-in state, and nothing else. No
// answer: the offline banner, and retry.
async function validateToken() {
  for (;;) {
    try {
      const audit = await api(`${sessionPath()}/audit`);
      setOnline(true);
      return audit;
    } catch (e) {
      if (e.status === undefined || e.status >= 500) {
        setOnline(false, `${escapeHtml(e.message)}; retrying…`);
        await new Promise((resolve) => setTimeout(resolve, 2000));
        continue;
      }
      const why = { 401: "unknown token", 403: "this token is not this session's expert token", 404: "no such session" }[e.status] || "refused";
      showSignIn(`The service refused this page's session or token: ${why} (${escapeHtml(e.message)}).`);
      return null;
    }
  }
}

// The spec (GET /api/spec, docs/protocol.md) names the planes' titles. Without it the page still
// works: a row shows its landmark instead of its title.
async function loadSpec() {
  try {
    const spec = await api("/api/spec");
    for (const p of spec.planes) planeSpecs[p.plane] = p;
  } catch (e) {
    toast(`Could not read the service's spec (${e.message}): plane titles are missing`, true);
  }
}

async function main() {
  if (!cfg.session || !cfg.token) {
    showSignIn(cfg.session ? "This address names a session but carries no token (a bookmark or a copied address does not): "
      + "open the session's link again, or sign in below." : "");
    return;
  }
  const audit = await validateToken();
  if (audit === null) return;
  $("signin").hidden = true;
  $("dashboard").hidden = false;
  await loadSpec();
  renderAudit(audit.entries || []);
  embedScene();
  pollSession();
  pollTargets();
  polling = [
    setInterval(pollSession, POLL_MS),
    setInterval(pollTargets, POLL_MS),
    setInterval(pollAudit, AUDIT_POLL_MS),
    setInterval(renderVideoStats, 250),
    setInterval(readViewerTag, 250),
  ];
}

main();
