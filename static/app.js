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

// Plane -> title, from the service's GET /api/spec (pipeline.spec.PLANE_TITLES): read before the
// first target list is drawn, so that the page holds no copy of its own.
const planeTitles = {};
const ROLES = ["fpv", "ultrasound"];
// The service's limit on an override reason (backend.quality.MAX_OVERRIDE_REASON).
const MAX_OVERRIDE_REASON = 500;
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
  if (h.connected && !state.pc && !state.connecting) connectVideo();
}

async function pollSession() {
  try {
    renderSession(await api(sessionPath()));
    if (state.sceneStale) embedScene();
  } catch (e) {
    $("headset-status").textContent = "service unreachable";
    $("headset-status").className = "pill pill-off";
    if (e.status === undefined) state.sceneStale = true; // no answer at all: the scene's link dropped too
    if (e.status === 401 || e.status === 403) showSetupError(`The service refused the token (${escapeHtml(e.message)}). Open the URL that pipg demo printed.`);
  }
}

// ------------------------------------------------------------------ targets

function stateCell(t) {
  const a = t.approval;
  let sub = "";
  if (t.state === "approved" && a) sub = (a.adjusted ? "adjusted · " : "") + (a.override ? "override · " : "") + (a.acked_at ? "on headset" : "sending…");
  if (t.state === "rejected" && t.reason) sub = t.reason;
  return `<span class="state state-${t.state}">${t.state}${sub ? ` <span class="sub">${escapeHtml(sub)}</span>` : ""}</span>`;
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

function renderTargets(doc) {
  const targets = doc.targets || [];
  state.registrationId = doc.registration_id;
  state.targets = targets;
  if ("quality" in doc) renderQuality(doc.quality);
  const override = lowConfidence();
  $("targets-empty").hidden = targets.length > 0;
  $("targets").hidden = targets.length === 0;
  const approved = targets.filter((t) => t.state === "approved").length;
  $("targets-count").textContent = targets.length ? `${approved} of ${targets.length} approved` : "";
  const rows = targets.map((t) => {
    const busy = state.busy.has(t.plane);
    const canApprove = !busy && !(t.state === "approved");
    const canReject = !busy && t.state !== "rejected";
    const title = planeTitles[t.plane] || t.landmark || "";
    return `<tr data-plane="${escapeHtml(t.plane)}" data-state="${escapeHtml(t.state)}" title="${escapeHtml(t.rule || "")}">
      <td><span class="plane-name">${escapeHtml(t.plane)}</span> ${stateCell(t)}<span class="plane-title">${escapeHtml(title)}</span></td>
      <td class="actions">
        <button class="btn btn-approve${override ? " override" : ""}" data-action="approve" data-plane="${escapeHtml(t.plane)}" ${canApprove ? "" : "disabled"}
          ${override ? 'title="low-confidence registration: asks for the reason of the override"' : ""}>${override ? "Approve…" : "Approve"}</button>
        <button class="btn btn-reject" data-action="reject" data-plane="${escapeHtml(t.plane)}" ${canReject ? "" : "disabled"}>Reject</button>
      </td></tr>`;
  });
  const html = rows.join("");
  const tbody = $("targets").querySelector("tbody");
  if (tbody.dataset.html !== html) {
    tbody.innerHTML = html;
    tbody.dataset.html = html;
  }
}

async function pollTargets() {
  try {
    renderTargets(await api(`${sessionPath()}/targets`));
  } catch (_) { /* shown by pollSession */ }
}

// Approving a target of a low-confidence registration is an override: the expert confirms
// having read the warning and says why (the service refuses it otherwise, 409). null: cancelled.
function askOverrideReason(plane) {
  const reasons = (state.quality.reasons || []).map((r) => `• ${r}`).join("\n");
  const answer = window.prompt(
    `Low-confidence registration — check before approving:\n${reasons}\n\n` +
    `Approve ${plane} anyway? Say why (recorded in the audit log, at most ${MAX_OVERRIDE_REASON} characters):`, "");
  if (answer === null) return null;
  const reason = answer.trim();
  if (!reason) { toast(`${plane}: not approved — an override needs a reason`, true); return null; }
  if (reason.length > MAX_OVERRIDE_REASON) {
    toast(`${plane}: not approved — the reason has ${reason.length} characters, at most ${MAX_OVERRIDE_REASON}`, true);
    return null;
  }
  return reason;
}

async function decide(action, plane) {
  const body = state.registrationId ? { registration_id: state.registrationId } : {};
  if (action === "approve" && lowConfidence()) {
    const reason = askOverrideReason(plane);
    if (reason === null) return;
    Object.assign(body, { override: true, override_reason: reason });
  }
  state.busy.add(plane);
  renderTargets({ registration_id: state.registrationId, targets: state.targets });
  try {
    const payload = Object.keys(body).length ? JSON.stringify(body) : undefined;
    const out = await api(`${sessionPath()}/targets/${encodeURIComponent(plane)}/${action}`, { method: "POST", body: payload });
    if (action === "approve") {
      const how = out.approval && out.approval.override ? " (override recorded)" : "";
      toast(out.created === false ? `${plane}: already approved` : `${plane} approved${how} — ${out.sent ? "sent to the headset" : "the headset gets it when it connects"}`);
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

$("targets").addEventListener("click", (ev) => {
  const btn = ev.target.closest("button[data-action]");
  if (btn && !btn.disabled) decide(btn.dataset.action, btn.dataset.plane);
});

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

function renderVideoStats() {
  sampleFrames();
  for (const role of ROLES) {
    const s = state.video[role];
    const v = $(`video-${role}`);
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

// ------------------------------------------------------------------ start

function showSetupError(html) {
  const el = $("setup-error");
  el.innerHTML = html;
  el.hidden = false;
}

// The token is checked first, with a call that only the session's expert token may make (the
// audit log; the session itself also answers the headset token). Nothing of the session, and no
// scene, is shown before the service accepts it. Refused: an error, and nothing else. No answer: retry.
async function validateToken() {
  for (;;) {
    try {
      return await api(`${sessionPath()}/audit`);
    } catch (e) {
      if (e.status === undefined || e.status >= 500) {
        showSetupError(`The service does not answer (${escapeHtml(e.message)}); retrying…`);
        await new Promise((resolve) => setTimeout(resolve, 2000));
        continue;
      }
      const why = { 401: "unknown token", 403: "this token is not this session's expert token", 404: "no such session" }[e.status] || "refused";
      showSetupError(`The service refused this page's session or token: ${why} (${escapeHtml(e.message)}). ` +
        "Open the URL that <code>pipg demo</code> printed.");
      return null;
    }
  }
}

// The spec (GET /api/spec, docs/protocol.md) names the planes' titles. Without it the page still
// works: a row shows its landmark instead of its title.
async function loadSpec() {
  try {
    const spec = await api("/api/spec");
    for (const p of spec.planes) planeTitles[p.plane] = p.title;
  } catch (e) {
    toast(`Could not read the service's spec (${e.message}): plane titles are missing`, true);
  }
}

async function main() {
  if (!cfg.session || !cfg.token) {
    showSetupError("This page needs <code>?session=…&amp;token=…</code>: open the URL that <code>pipg demo</code> printed.");
    return;
  }
  const audit = await validateToken();
  if (audit === null) return;
  $("setup-error").hidden = true;
  await loadSpec();
  renderAudit(audit.entries || []);
  embedScene();
  pollSession();
  pollTargets();
  setInterval(pollSession, POLL_MS);
  setInterval(pollTargets, POLL_MS);
  setInterval(pollAudit, AUDIT_POLL_MS);
  setInterval(renderVideoStats, 500);
}

main();
