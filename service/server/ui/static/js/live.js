// Live feedback page: big numbers for the chosen exercise's joints, a target band per joint,
// a repetition counter with the last repetition's ROM, the last seconds as a chart, and the
// camera image with the estimator's skeleton.
//
// URL: ?source=server|webcam|jpeg|stream:<id>  &exercise=<EXERCISES key>  &targets=knee_angle:80-100
//      &session=<id>&invite=<token> (a patient's link: their own webcam, nothing else)  &diag=0
// Every number is blanked, with the reason in words, when the stream stalls or no person is seen.
// `window.live` holds the state and the diagnostics (for tests and the benchmark).

import { Api, signIn } from "./api.js";
import { AngleStream } from "./stream.js";
import { BAND_WORDS, EXERCISES, bandState, channelsFor, fmt, formatTargets, parseTargets, sideOf, trustOf }
  from "./channels.js";
import { LiveChart } from "./chart.js";
import { clearSkeleton, drawSkeleton } from "./skeleton.js";
import { BrowserPose, JpegSender, LandmarkSender, nowS, openWebcam } from "./webcam.js";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const invite = params.get("invite") || "";
const api = new Api({ invite });

const state = {
  source: params.get("source") || (invite ? "webcam" : "server"),
  exercise: EXERCISES[params.get("exercise")] ? params.get("exercise") : "squat",
  targets: null, // joint -> [lo, hi]
  hello: null,
  shown: [], // channels on screen: {index, name, label, side, role, clinical}
  latest: null,
  renderedSeq: null,
  streamState: "idle",
  statusText: "",
  reps: { base: null, count: 0, lastRom: null, window: null },
  diag: { chartPoints: 0, loadToFirstAngleMs: null, renderFps: 0, e2eMs: null, e2eP50Ms: null, framesRendered: 0,
    missed: 0, poseFps: null, sentMessages: 0, sentBytes: 0, imageBytesSent: 0, path: "" },
};
window.live = state;

let stream = null;
let sender = null;
let pose = null;
let chart = null;
const renderTimes = [];
const delays = [];

// -- set-up ---------------------------------------------------------------------------------
function fillExercises() {
  const sel = $("exercise");
  for (const [key, ex] of Object.entries(EXERCISES)) sel.add(new Option(ex.label, key));
  sel.value = state.exercise;
  sel.onchange = () => {
    state.exercise = sel.value;
    state.targets = { ...EXERCISES[state.exercise].targets };
    updateUrl();
    layout();
  };
  const fromUrl = parseTargets(params.get("targets"));
  state.targets = params.has("targets") ? fromUrl : { ...EXERCISES[state.exercise].targets };
}

function updateUrl() {
  const q = new URLSearchParams(location.search);
  q.set("exercise", state.exercise);
  q.set("source", state.source);
  const t = formatTargets(state.targets);
  if (t) q.set("targets", t); else q.delete("targets");
  history.replaceState(null, "", `${location.pathname}?${q}`);
}

function targetsPanel() {
  const button = $("targets-button");
  const panel = $("targets");
  button.onclick = () => {
    panel.hidden = !panel.hidden;
    button.setAttribute("aria-expanded", String(!panel.hidden));
    if (!panel.hidden) fillTargetRows();
  };
  $("targets-apply").onclick = () => {
    const next = {};
    for (const row of panel.querySelectorAll(".row")) {
      const lo = parseFloat(row.querySelector(".lo").value);
      const hi = parseFloat(row.querySelector(".hi").value);
      if (Number.isFinite(lo) && Number.isFinite(hi) && lo < hi) next[row.dataset.joint] = [lo, hi];
    }
    state.targets = next;
    updateUrl();
    layout();
  };
}

function fillTargetRows() {
  const rows = $("target-rows");
  rows.replaceChildren();
  for (const joint of EXERCISES[state.exercise].joints) {
    const [lo, hi] = state.targets[joint] || ["", ""];
    const label = state.hello?.channels.find((c) => c.name.startsWith(joint))?.label || joint;
    const row = document.createElement("div");
    row.className = "row";
    row.dataset.joint = joint;
    row.innerHTML = `<span class="name"></span>
      <label>from <input class="lo" type="number" step="1" inputmode="numeric"></label>
      <label>to <input class="hi" type="number" step="1" inputmode="numeric"></label> degrees`;
    row.querySelector(".name").textContent = label;
    row.querySelector(".lo").value = lo;
    row.querySelector(".hi").value = hi;
    row.querySelector(".lo").dataset.testid = `target-lo-${joint}`;
    row.querySelector(".hi").dataset.testid = `target-hi-${joint}`;
    rows.append(row);
  }
}

// -- the display for a hello -----------------------------------------------------------------
function layout() {
  const hello = state.hello;
  const cards = $("cards");
  cards.replaceChildren();
  if (chart) { chart.destroy(); chart = null; }
  if (!hello) return;
  state.shown = channelsFor(hello, EXERCISES[state.exercise].joints);
  $("warning").hidden = !hello.warning;
  $("warning").textContent = hello.warning ? `⚠ ${hello.warning}. Numbers are for guidance only.` : "";
  for (const ch of state.shown) {
    const card = document.createElement("article");
    card.className = "card";
    card.dataset.channel = ch.name;
    card.dataset.testid = `card-${ch.name}`;
    const trust = trustOf(ch, hello);
    card.innerHTML = `<h3><span class="label"></span> ${trust.text ? `<span class="badge ${trust.cls}"></span>` : ""}</h3>
      <div class="qualifier muted"></div>
      <div class="value" data-testid="value-${ch.name}"><span class="num">—</span><span class="unit">°</span></div>
      <div class="band" data-testid="band-${ch.name}"></div>`;
    const [short, qualifier] = splitLabel(ch.label);
    card.querySelector(".label").textContent = withSide({ ...ch, label: short });
    card.querySelector(".qualifier").textContent = qualifier;
    card.title = withSide(ch);
    if (trust.text) card.querySelector(".badge").textContent = trust.text;
    cards.append(card);
  }
  const bands = [...new Set(state.shown.map((c) => c.name.replace(/_(r|l)$/, "")))]
    .filter((j) => state.targets[j]).map((j) => ({ lo: state.targets[j][0], hi: state.targets[j][1] }));
  chart = new LiveChart($("chart"), state.shown.map((c) => ({
    label: withSide(c), side: sideOf(c.name) })), { bands });
  if (!$("targets").hidden) fillTargetRows();
}

/** "Hip flexion (thigh to pelvis)" -> ["Hip flexion", "thigh to pelvis"]: the card shows the
 * qualifier on its own smaller line. */
function splitLabel(label) {
  const m = label.match(/^(.*?)\s*\((.*)\)\s*$/);
  return m && !["right", "left"].includes(m[2].toLowerCase()) ? [m[1], m[2]] : [label, ""];
}

/** The channel's label, with its side unless the label says it already. */
function withSide(ch) {
  const side = sideOf(ch.name);
  return side && !ch.label.toLowerCase().includes(side) ? `${ch.label} (${side})` : ch.label;
}

// -- frames ----------------------------------------------------------------------------------
function onHello(hello) {
  state.hello = hello;
  state.hellos = stream ? stream.hellos : 0;
  state.reconnects = stream ? stream.reconnects : 0;
  state.reps.base = null; // resync: counts restart from this stream's next frame
  state.reps.window = null;
  layout();
  if (state.source === "server" || state.source.startsWith("stream:")) serverPreview(hello);
}

function onFrame(frame) {
  state.latest = frame;
  if (state.reps.base === null) state.reps.base = frame.reps;
  const values = state.shown.map((c) => frame.angles[c.index]);
  if (chart) {
    if (frame.valid) chart.push(frame.t, values); else chart.gap(frame.t);
  }
  trackRepetitions(frame, values);
}

function trackRepetitions(frame, values) {
  const r = state.reps;
  const primary = state.shown.filter((c) => c.name.replace(/_(r|l)$/, "") === state.shown[0]?.name.replace(/_(r|l)$/, ""));
  if (!r.window) r.window = primary.map(() => ({ min: Infinity, max: -Infinity }));
  primary.forEach((c, i) => {
    const v = frame.angles[c.index];
    if (frame.valid && Number.isFinite(v)) {
      r.window[i].min = Math.min(r.window[i].min, v);
      r.window[i].max = Math.max(r.window[i].max, v);
    }
  });
  const count = Math.max(0, frame.reps - r.base);
  if (count !== r.count) {
    if (count > r.count) {
      r.lastRom = primary.map((c, i) => ({ label: c.label, side: sideOf(c.name), rom: r.window[i].max - r.window[i].min }));
    }
    r.count = count;
    r.window = null;
  }
}

function render() {
  requestAnimationFrame(render);
  const f = state.latest;
  const live = state.streamState === "live";
  const person = live && f && f.valid;
  banner(live ? (f && !f.valid ? `No person in view${f.reason ? ` (${f.reason})` : ""}. Step into the camera's view.` : "")
    : state.statusText, !live && !["connecting", "finished"].includes(state.streamState));
  if (!f || (f.seq === state.renderedSeq && live)) {
    if (!live) blankCards();
    return;
  }
  state.renderedSeq = f.seq;
  for (const ch of state.shown) {
    const card = document.querySelector(`.card[data-channel="${ch.name}"]`);
    if (!card) continue;
    const v = person ? f.angles[ch.index] : NaN;
    card.querySelector(".num").textContent = fmt(v);
    card.classList.toggle("stale", !person);
    const band = state.targets[ch.name.replace(/_(r|l)$/, "")];
    const where = person ? bandState(v, band) : null;
    card.dataset.band = where || "";
    card.querySelector(".band").textContent = where
      ? `${BAND_WORDS[where]} (${band[0]}–${band[1]}°)` : band ? `target ${band[0]}–${band[1]}°` : "";
  }
  $("reps").textContent = String(state.reps.count);
  $("rep-rom").textContent = state.reps.lastRom
    ? `Last repetition: ${state.reps.lastRom.map((x) => `${x.side || x.label} ${fmt(x.rom)}°`).join(", ")} range of motion`
    : "Last repetition: —";
  if (chart && chart.draw()) state.diag.chartPoints = chart.points;
  if (state.source === "server" || state.source.startsWith("stream:")) {
    const kp = state.hello?.keypoints;
    if (kp && f.kp && person) drawSkeleton($("overlay"), f.kp, kp.image_size);
    else if (kp) clearSkeleton($("overlay"));
  }
  measure(f, person);
}

function blankCards() {
  for (const card of document.querySelectorAll(".card")) {
    card.querySelector(".num").textContent = "—";
    card.classList.add("stale");
    card.dataset.band = "";
  }
}

function banner(text, bad) {
  const el = $("banner");
  el.hidden = !text;
  el.textContent = text;
  el.classList.toggle("bad", Boolean(bad));
}

function measure(f, person) {
  const d = state.diag;
  const now = performance.now();
  d.framesRendered += 1;
  renderTimes.push(now);
  while (renderTimes.length && renderTimes[0] < now - 2000) renderTimes.shift();
  d.renderFps = renderTimes.length / 2;
  if (person && d.loadToFirstAngleMs === null && state.shown.some((c) => Number.isFinite(f.angles[c.index]))) {
    d.loadToFirstAngleMs = now; // performance.now() counts from the page's navigation start
  }
  // capture time on the wall clock: the page's own for webcam paths, the server's otherwise
  const captureMs = state.source === "webcam" || state.source === "jpeg" ? f.t * 1000
    : (f.age_ms === null || f.age_ms === undefined ? null : f.sent_ms - f.age_ms);
  d.e2eMs = captureMs === null ? null : Date.now() - captureMs;
  if (d.e2eMs !== null) {
    delays.push(d.e2eMs);
    if (delays.length > 120) delays.shift();
    d.e2eP50Ms = [...delays].sort((a, b) => a - b)[Math.floor(delays.length / 2)];
  }
  d.missed = stream ? stream.gaps : 0;
  if (sender) {
    d.sentMessages = sender.sent;
    d.sentBytes = sender.sentBytes;
    d.imageBytesSent = sender instanceof JpegSender ? sender.sentBytes : 0;
    d.poseFps = sender instanceof LandmarkSender ? sender.fps : null;
  }
  if (!(d.framesRendered % 10)) showDiag();
}

function showDiag() {
  const d = state.diag;
  const el = $("diag");
  if (params.get("diag") === "0") { el.hidden = true; return; }
  const lines = [
    `path        ${d.path}`,
    `first angle ${d.loadToFirstAngleMs === null ? "—" : `${Math.round(d.loadToFirstAngleMs)} ms after load`}`,
    `rendered    ${d.renderFps.toFixed(1)} frames/s`,
    `delay       ${d.e2eP50Ms === null ? "n/a" : `${Math.round(d.e2eP50Ms)} ms`} capture → screen (median)`,
    `missed      ${d.missed} frames`,
  ];
  if (d.poseFps !== null) lines.push(`pose here   ${d.poseFps.toFixed(1)} frames/s`);
  if (sender) lines.push(`sent        ${d.sentMessages} messages, ${(d.sentBytes / 1024).toFixed(0)} KiB`
    + `${d.imageBytesSent ? " (camera images)" : " (landmarks only, no images)"}`);
  el.textContent = lines.join("\n");
}

// -- sources ---------------------------------------------------------------------------------
function attach(s) {
  stream = s;
  s.addEventListener("hello", (e) => onHello(e.detail.hello));
  s.addEventListener("frame", (e) => onFrame(e.detail.frame));
  s.addEventListener("status", (e) => {
    state.streamState = e.detail.state;
    state.statusText = e.detail.text;
    const pill = $("status");
    pill.dataset.state = e.detail.state;
    pill.textContent = { live: "Live", stalled: "Stalled", reconnecting: "Reconnecting", connecting: "Connecting",
      refused: "Refused", ended: "Ended" }[e.detail.state] || e.detail.state;
    if (e.detail.state !== "live" && chart && state.latest) chart.gap(state.latest.t + 1e-3);
    if (s.refusal && sender) sender.stop(); // refused or over: nothing more to send (never retried)
  });
  s.addEventListener("message", (e) => {
    const msg = e.detail.msg;
    if (msg.type === "ready" && sender) sender.ready = true;
    if (msg.type === "error" && msg.seq === null) state.statusText = `Refused: ${msg.reason}`;
  });
  s.start();
}

async function serverPreview(hello) {
  const img = $("preview");
  const note = $("camera-note");
  $("video").hidden = true;
  if (!hello.keypoints) {
    img.hidden = true;
    note.textContent = "Camera image off: the server's preview is not enabled (--preview).";
    return;
  }
  if (!img.hidden && img.src) return;
  try {
    img.src = await api.ticketedUrl("/api/preview.mjpg");
    img.hidden = false;
    note.textContent = "";
  } catch (err) {
    note.textContent = `Camera image unavailable: ${err.detail || err.message}`;
  }
}

function startServer(path) {
  state.diag.path = `server camera (${path})`;
  $("overlay").classList.remove("mirrored");
  attach(new AngleStream({ url: () => api.wsUrl(path) }));
}

async function startWebcam(kind) {
  const video = $("video");
  $("preview").hidden = true;
  video.hidden = false;
  video.classList.add("mirrored"); // a mirror for the patient; the estimator gets the real image
  $("overlay").classList.add("mirrored");
  $("camera-note").textContent = "Opening your camera…";
  try {
    await openWebcam(video);
  } catch (err) {
    $("camera-note").textContent = "";
    banner(`Your camera could not be opened: ${err.message}. Allow camera access and reload the page.`, true);
    return;
  }
  if (kind === "webcam") {
    try {
      $("camera-note").textContent = "Loading the pose model on this device…";
      pose = new BrowserPose({ modelComplexity: Number(params.get("model") ?? 1) });
      await pose.init();
    } catch (err) {
      pose = null;
      kind = "jpeg";
      $("camera-note").textContent = `This device cannot run the pose model (${err.message}); `
        + "the camera image is sent to the server for analysis instead (it is not stored).";
    }
  }
  const path = kind === "webcam" ? "/ws/ingest" : "/ws/camera";
  state.diag.path = kind === "webcam" ? "webcam, pose in this browser (landmarks sent)" : "webcam, JPEG to the server";
  if (kind === "webcam") {
    $("camera-note").textContent = "Your video stays on this device; only body landmarks are sent."
      + (state.role === "clinician" ? " This is your preview: only you see it, and it is never recorded." : "");
  }
  else if (!$("camera-note").textContent.includes("cannot")) {
    $("camera-note").textContent = "Camera frames are sent to the server for analysis (not stored).";
  }
  const s = new AngleStream({ url: () => api.wsUrl(path), onOpen: (ws) => { sender.ready = false; ws.send(sender.hello()); } });
  sender = kind === "webcam"
    ? new LandmarkSender(s, pose, video, { onResult: (r) => drawLocal(r, video) })
    : new JpegSender(s, video);
  attach(s);
  sender.run();
}

function drawLocal(results, video) {
  if (results.poseLandmarks) {
    drawSkeleton($("overlay"), results.poseLandmarks.flatMap((p) => [p.x, p.y, p.visibility ?? 1]),
      [video.videoWidth, video.videoHeight], { normalised: true });
  } else clearSkeleton($("overlay"));
}

function stopAll() {
  if (sender) sender.stop();
  if (stream) stream.stop();
  if (pose) pose.close();
  for (const track of $("video").srcObject?.getTracks() || []) track.stop();
  $("video").srcObject = null;
  clearSkeleton($("overlay"));
  sender = null;
  stream = null;
  pose = null;
  state.hello = null;
  state.latest = null;
  layout();
}

/** A clinician makes a patient's link: a session, an invite for it, this page's exercise and bands. */
function inviteDialog() {
  const dialog = $("invite-dialog");
  $("invite-button").hidden = false;
  $("invite-button").onclick = () => {
    $("invite-result").hidden = true;
    $("invite-error").textContent = "";
    dialog.showModal();
    $("invite-subject").focus();
  };
  $("invite-cancel").onclick = () => dialog.close();
  $("invite-copy").onclick = () => navigator.clipboard?.writeText($("invite-link").value);
  $("invite-form").onsubmit = async (ev) => {
    ev.preventDefault();
    try {
      const session = await api.post("/api/sessions", {
        subject: $("invite-subject").value.trim(), exercise: EXERCISES[state.exercise].label,
        consent: { given: $("invite-consent").checked, by: $("invite-by").value.trim(),
          text: "telerehabilitation session from home (patient link)" } });
      const inv = await api.post(`/api/sessions/${encodeURIComponent(session.id)}/invites`,
        { ttl_s: Number($("invite-ttl").value), scopes: ["ingest", "stream"] });
      const q = new URLSearchParams({ session: session.id, invite: inv.token, exercise: state.exercise });
      const t = formatTargets(state.targets);
      if (t) q.set("targets", t);
      $("invite-link").value = `${location.origin}/live?${q}`;
      $("invite-result").hidden = false;
      $("invite-link").select();
    } catch (err) {
      $("invite-error").textContent = `The link could not be made: ${err.detail || err.message}`;
    }
  };
}

/** A patient ends their session: the page says so on the socket (`{"type": "finish"}`, sent before
 * the close), so the server stops and summarises it at once; a bare close would only pause it for
 * the resume grace (a network drop looks the same). */
function finish() {
  if (stream) stream.send(JSON.stringify({ type: "finish" }));
  stopAll();
  $("finish").hidden = true;
  state.streamState = "finished";
  state.statusText = "Session finished and saved. Thank you — you can close this page.";
  $("status").textContent = "Finished";
  $("status").dataset.state = "ended";
}

async function start() {
  stopAll();
  const src = state.source;
  if (src === "webcam" || src === "jpeg") await startWebcam(src);
  else if (src.startsWith("stream:")) startServer(`/ws/streams/${encodeURIComponent(src.slice(7))}`);
  else startServer("/ws/live");
}

async function main() {
  fillExercises();
  targetsPanel();
  const sel = $("source");
  if (state.source.startsWith("stream:")) sel.add(new Option(`Stream ${state.source.slice(7)}`, state.source));
  sel.value = state.source;
  if (invite) sel.disabled = true; // a patient's link: their own webcam only
  sel.onchange = () => { state.source = sel.value; updateUrl(); start(); };
  $("reset-reps").onclick = () => {
    state.reps.base = state.latest ? state.latest.reps : null;
    state.reps.count = 0;
    state.reps.lastRom = null;
    state.renderedSeq = null;
  };
  if (invite) {
    $("finish").hidden = false;
    $("finish").onclick = finish;
  }
  updateUrl();
  if (!invite) {
    const who = await signIn(api, $("key-dialog"));
    state.role = who.role; // a clinician's own webcam is a preview (never recorded)
    if (who.role === "clinician" || who.role === "admin") inviteDialog();
  }
  requestAnimationFrame(render);
  await start();
}

main().catch((err) => banner(`The page failed to start: ${err.message}`, true));
window.nowS = nowS;
