// Live feedback page: big numbers for the chosen exercise's joints, a target band per joint,
// a repetition counter with the last repetition's ROM, the last seconds as a chart, and the
// camera image with the estimator's skeleton.
//
// URL: ?source=server|webcam|jpeg|stream:<id>  &exercise=<EXERCISES key>  &targets=knee_angle:80-100
//      &diag=1 (the diagnostics box; off by default)
// A patient's link: /live#session=<id>&invite=<token>&exercise=...&targets=... (the fragment is
// never sent to a server, so the token stays out of logs; `?invite=` is still read). It opens the
// patient's screen: the exercise's name and instruction, one big cue, the target band, the count
// and "Finish"; their own webcam, nothing else (body.patient; `.clinician-only` is not shown).
// Every number is blanked, with the reason in words, when the stream stalls or no person is seen.
// `window.live` holds the state and the diagnostics (for tests and the benchmark).

import { Api, signIn } from "./api.js";
import { AngleStream } from "./stream.js";
import { BAND_SHORT, BAND_WORDS, EXERCISES, bandState, channelsFor, fmt, formatTargets, jointOf, labelOf, parseTargets,
  sideOf, trustOf } from "./channels.js";
import { LiveChart } from "./chart.js";
import { clearSkeleton, drawSkeleton } from "./skeleton.js";
import { BrowserPose, JpegSender, LandmarkSender, nowS, openWebcam } from "./webcam.js";

const $ = (id) => document.getElementById(id);
const query = new URLSearchParams(location.search);
const fragment = new URLSearchParams(location.hash.slice(1));
/** A page parameter: the fragment's (a patient's link) before the query's. */
const param = (name) => fragment.get(name) ?? query.get(name);
const has = (name) => fragment.has(name) || query.has(name);
const invite = param("invite") || "";
const patient = Boolean(invite);
const api = new Api({ invite });

const state = {
  patient,
  source: patient ? "webcam" : param("source") || "server",
  exercise: EXERCISES[param("exercise")] ? param("exercise") : "squat",
  t0: null, // the stream's first frame time seen since its hello (the chart's x = 0)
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
  const fromUrl = parseTargets(param("targets"));
  state.targets = has("targets") ? fromUrl : { ...EXERCISES[state.exercise].targets };
}

function updateUrl() {
  if (patient) return; // a patient's link stays as it came (a reload resumes the session)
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
    const ch = state.hello?.channels.find((c) => jointOf(c.name) === joint);
    const label = ch ? labelOf(ch).name : joint; // one band for both sides: no side in the name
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
  // NOT VALIDATED once per screen (the hello's warning), never on every card
  $("warning").hidden = !hello.warning || patient;
  $("warning").textContent = hello.warning ? `⚠ ${hello.warning}. Numbers are for guidance only.` : "";
  $("guidance").textContent = hello.warning ? "Guidance from the camera, not a clinical measurement." : "";
  for (const ch of state.shown) {
    const card = document.createElement("article");
    const name = labelOf(ch);
    card.className = "card";
    card.dataset.channel = ch.name;
    card.dataset.side = name.side || "";
    card.dataset.testid = `card-${ch.name}`;
    const trust = trustOf(ch, hello);
    const badge = trust.cls === "info" || (trust.text && !hello.warning) ? trust : null;
    card.innerHTML = `<h3>${name.side ? `<span class="side"></span> ` : ""}<span class="label"></span>
        ${badge ? `<span class="badge ${badge.cls}"></span>` : ""}</h3>
      <div class="qualifier muted"></div>
      <div class="value" data-testid="value-${ch.name}"><span class="num">—</span><span class="unit">°</span></div>
      <div class="band" data-testid="band-${ch.name}"><span class="cue-word"></span> <span class="cue-band"></span></div>`;
    if (name.side) card.querySelector(".side").textContent = name.side;
    card.querySelector(".label").textContent = name.name;
    card.querySelector(".qualifier").textContent = name.qualifier;
    card.title = name.qualifier ? `${name.full} (${name.qualifier})` : name.full;
    if (badge) card.querySelector(".badge").textContent = badge.text;
    card.classList.toggle("has-target", Boolean(state.targets[jointOf(ch.name)]));
    cards.append(card);
  }
  const bands = [...new Set(state.shown.map((c) => jointOf(c.name)))]
    .filter((j) => state.targets[j]).map((j) => ({ lo: state.targets[j][0], hi: state.targets[j][1] }));
  if (!patient) {
    chart = new LiveChart($("chart"), state.shown.map((c) => ({ label: labelOf(c).full, side: sideOf(c.name) })),
      { bands, origin: state.t0 });
  }
  targetLine();
  if (!$("targets").hidden) fillTargetRows();
}

/** The patient's target, in words: "Target: knee flexion 80–100°" (or what to do without one). */
function targetLine() {
  const el = $("target-line");
  const joint = cueJoint();
  if (!joint) {
    el.textContent = "No target set: move as your clinician showed you.";
    return;
  }
  const ch = state.shown.find((c) => jointOf(c.name) === joint);
  const [lo, hi] = state.targets[joint];
  const band = document.createElement("span");
  band.className = "nowrap";
  band.textContent = `${lo}–${hi}°`;
  el.replaceChildren(`Target: ${ch ? labelOf(ch).name.toLowerCase() : joint} `, band);
}

/** The joint the patient's single cue follows: the exercise's first joint with a target. */
function cueJoint() {
  return EXERCISES[state.exercise].joints.find((j) => state.targets[j] && state.shown.some((c) => jointOf(c.name) === j))
    || null;
}

/** One cue for the patient from both sides of the cue joint: IN RANGE when a side is inside the
 * band (a one-sided exercise moves one side), else the side nearest the band says which way. */
function patientCue(f, person) {
  const joint = cueJoint();
  if (!joint) return { band: "", text: person ? "Keep going" : "—" };
  if (!person) return { band: "", text: "—" };
  const band = state.targets[joint];
  const sides = state.shown.filter((c) => jointOf(c.name) === joint)
    .map((c) => ({ v: f.angles[c.index], side: sideOf(c.name) })).filter((x) => Number.isFinite(x.v));
  if (!sides.length) return { band: "", text: "—" };
  const off = (v) => (v < band[0] ? band[0] - v : v > band[1] ? v - band[1] : 0);
  const best = sides.reduce((a, b) => (off(b.v) < off(a.v) ? b : a));
  const where = bandState(best.v, band);
  return { band: where, text: BAND_WORDS[where] };
}

// -- frames ----------------------------------------------------------------------------------
/** Whether hello `b` repeats `a`'s layout: only its filter and rate differ (docs/protocol.md "hello"). */
function sameLayout(a, b) {
  const layout = ({ filter, nominal_rate_hz, ...rest }) => JSON.stringify(rest);
  return layout(a) === layout(b);
}

function onHello(hello) {
  // the same layout again on the same connection (its rate now known, its filter redesigned):
  // keep the chart, the cards and the repetition count
  const again = Boolean(state.hello && stream && state.reconnects === stream.reconnects
    && sameLayout(state.hello, hello));
  state.hello = hello;
  state.hellos = stream ? stream.hellos : 0;
  state.reconnects = stream ? stream.reconnects : 0;
  if (again) return;
  state.reps.base = null; // resync: counts restart from this stream's next frame
  state.reps.window = null;
  state.t0 = null;
  layout();
  if (state.source === "server" || state.source.startsWith("stream:")) serverPreview(hello);
}

function onFrame(frame) {
  state.latest = frame;
  if (state.t0 === null) {
    state.t0 = frame.t;
    if (chart) chart.origin = frame.t;
  }
  if (state.reps.base === null) state.reps.base = frame.reps;
  const values = state.shown.map((c) => frame.angles[c.index]);
  if (chart) {
    if (frame.valid) chart.push(frame.t, values); else chart.gap(frame.t);
  }
  trackRepetitions(frame, values);
}

function trackRepetitions(frame) {
  const r = state.reps;
  const primary = state.shown.filter((c) => jointOf(c.name) === jointOf(state.shown[0]?.name || ""));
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
      r.lastRom = primary.map((c, i) => ({ label: labelOf(c).name, side: sideOf(c.name), rom: r.window[i].max - r.window[i].min }));
    }
    r.count = count;
    r.window = null;
  }
}

/** "No person in view" is said once nobody was seen for this long (a frame or two without a
 * pose, e.g. the fit catching up, only blanks the numbers: the message does not flicker). */
const NO_PERSON_HOLD_MS = 400;

function render() {
  requestAnimationFrame(render);
  const f = state.latest;
  const live = state.streamState === "live";
  const person = live && f && f.valid;
  if (person || !f) state.nobodySince = null;
  else if (state.nobodySince == null) state.nobodySince = performance.now();
  const nobody = live && f && !f.valid && performance.now() - state.nobodySince >= NO_PERSON_HOLD_MS;
  if (!state.cameraProblem) {
    banner(live ? (nobody ? `No person in view${f.reason && !patient ? ` (${f.reason})` : ""}. Step into the camera's view.` : "")
      : state.statusText, !live && !["connecting", "finished", "reconnecting", "stalled"].includes(state.streamState));
  }
  if (!f || (f.seq === state.renderedSeq && live)) {
    if (!live) blankCards();
    return;
  }
  state.renderedSeq = f.seq;
  for (const ch of state.shown) {
    const card = document.querySelector(`.card[data-channel="${ch.name}"]`);
    if (!card) continue;
    const v = person ? f.angles[ch.index] : NaN;
    // a value outside the joint's plausible range arrives blanked and flagged (docs/protocol.md)
    const outOfRange = person && Array.isArray(f.implausible) && f.implausible.includes(ch.index);
    card.querySelector(".num").textContent = outOfRange ? "out of range" : fmt(v);
    card.classList.toggle("out-of-range", outOfRange);
    card.classList.toggle("stale", !person);
    const band = state.targets[jointOf(ch.name)];
    const where = person ? bandState(v, band) : null;
    card.dataset.band = where || "";
    card.querySelector(".cue-word").textContent = where ? BAND_SHORT[where] : band ? "—" : "";
    card.querySelector(".cue-band").textContent = band ? `target ${band[0]}–${band[1]}°` : "";
  }
  const cue = patientCue(f, person);
  $("cue").textContent = cue.text;
  $("cue").dataset.band = cue.band || "";
  $("reps").textContent = String(state.reps.count);
  $("rep-rom").textContent = state.reps.lastRom
    ? `Last repetition: ${state.reps.lastRom.map((x) => `${x.side || x.label} ${fmt(x.rom)}°`).join(", ")} (range of motion)`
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
    card.classList.remove("out-of-range");
    card.classList.add("stale");
    card.dataset.band = "";
  }
  $("cue").textContent = "—";
  $("cue").dataset.band = "";
}

/** The one message line over the camera (it never moves the layout: it is drawn over the image). */
function banner(text, bad) {
  const el = $("banner");
  if (el.textContent !== text) el.textContent = text;
  el.hidden = !text;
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

/** The diagnostics box: only with `diag=1` in the URL (never on a patient's screen). */
function showDiag() {
  const d = state.diag;
  const el = $("diag");
  el.hidden = patient || param("diag") !== "1";
  if (el.hidden) return;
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

// -- what a patient is told ------------------------------------------------------------------
/** A patient's words for a socket's end (docs/protocol.md "Close codes and refusals"). */
function patientMessage(code, reason) {
  const r = (reason || "").toLowerCase();
  if (reason === LINK_GONE) return reason;
  if (r.includes("expired")) return "This link has expired. Ask your clinician for a new link.";
  if (r.includes("invite was revoked")) {
    return "Your clinician has withdrawn this link. Ask your clinician for a new link if you still need one.";
  }
  if (r.includes("taken over") || r.includes("another connection")) {
    return "This link was opened on another device, which now carries on the session. "
      + "Continue there, or reload this page to continue here.";
  }
  if (code === 1000 && r.includes("session finished")) return FINISHED;
  if (code === 1000 && r.includes("clinician")) return "Your clinician has ended this session. Thank you — you can close this page.";
  if (code === 1000) {
    return `This session has ended${reason ? ` (${reason})` : ""}. Thank you — you can close this page. `
      + "Ask your clinician for a new link to record again.";
  }
  return `The session cannot go on (${reason || "refused by the server"}). Reload the page; `
    + "tell your clinician if it happens again.";
}

const FINISHED = "Session finished and saved. Thank you — you can close this page.";
const LINK_GONE = "This link no longer works: it has expired, been withdrawn, or its session is over. "
  + "Ask your clinician for a new link.";

/** Words for a camera that could not be opened (getUserMedia's error names). */
function cameraProblem(err) {
  if (err.name === "NotAllowedError" || err.name === "SecurityError") {
    return "The camera is blocked. Allow the camera in your browser's address bar (the camera icon), "
      + "then reload this page.";
  }
  if (err.name === "NotFoundError" || err.name === "OverconstrainedError") {
    return "No camera was found on this device. Connect a camera, then reload this page.";
  }
  if (err.name === "NotReadableError") {
    return "The camera is in use by another program. Close that program, then reload this page.";
  }
  return `Your camera could not be opened (${err.message}). Allow the camera in your browser's address bar and reload the page.`;
}

/** For an invite's socket that never opened: whether the server answers while refusing the
 * handshake (twice running), i.e. the link no longer works, rather than the network being down. */
function invitationGone() {
  let refusedInARow = 0;
  return async () => {
    try {
      await fetch("/api/whoami", { cache: "no-store" }); // any answer: the server is reachable
    } catch {
      refusedInARow = 0;
      return null;
    }
    refusedInARow += 1;
    return refusedInARow >= 2 ? LINK_GONE : null;
  };
}

// -- sources ---------------------------------------------------------------------------------
function attach(s) {
  stream = s;
  s.addEventListener("hello", (e) => onHello(e.detail.hello));
  s.addEventListener("frame", (e) => onFrame(e.detail.frame));
  s.addEventListener("status", (e) => {
    state.streamState = e.detail.state;
    state.statusText = patient ? patientText(s, e.detail) : e.detail.text;
    if (!patient && s.refusal && /may not open \/ws\/camera/.test(s.refusal.reason || "")) {
      state.statusText = `Not allowed: ${s.refusal.reason}. Choose “My webcam (pose runs here)” instead: `
        + "your own preview, never recorded.";
    }
    const pill = $("status");
    pill.dataset.state = e.detail.state;
    pill.textContent = { live: "Live", stalled: patient ? "Waiting" : "Stalled", reconnecting: "Reconnecting",
      connecting: "Connecting", refused: patient ? "Stopped" : "Refused", ended: "Ended" }[e.detail.state]
      || e.detail.state;
    if (e.detail.state !== "live" && chart && state.latest) chart.gap(state.latest.t + 1e-3);
    if (s.refusal) releaseCamera(); // refused or over: nothing more to send (never retried)
    if (s.refusal && patient) $("finish").hidden = true;
  });
  s.addEventListener("message", (e) => {
    const msg = e.detail.msg;
    if (msg.type === "ready" && sender) sender.ready = true;
    if (msg.type === "error" && msg.seq === null) state.statusText = `Refused: ${msg.reason}`;
  });
  s.start();
}

/** What a patient reads for a stream status (their words, not the protocol's). */
function patientText(s, { state: st, text }) {
  if (s.refusal) return patientMessage(s.refusal.code, s.refusal.reason || s.refusal.text);
  if (st === "reconnecting") return "The connection was lost. Reconnecting… your session carries on when it is back.";
  if (st === "stalled") return "Waiting for the connection…";
  if (st === "connecting") return "Connecting…";
  return text;
}

/** Refused or over: the sender stops and the camera is released (its light goes off). */
function releaseCamera() {
  if (sender) sender.stop();
  for (const track of $("video").srcObject?.getTracks() || []) track.stop();
}

async function serverPreview(hello) {
  const img = $("preview");
  const note = $("camera-note");
  $("video").hidden = true;
  if (!hello.keypoints) {
    img.hidden = true;
    note.textContent = "No camera image: the server does not share its camera's picture "
      + "(an administrator can turn its preview on).";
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
    state.cameraProblem = cameraProblem(err);
    state.streamState = "refused";
    $("status").textContent = "No camera";
    $("status").dataset.state = "refused";
    banner(state.cameraProblem, true);
    return;
  }
  if (kind === "webcam") {
    try {
      $("camera-note").textContent = "Loading the pose model on this device…";
      pose = new BrowserPose({ modelComplexity: Number(param("model") ?? 1) });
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
  const s = new AngleStream({ url: () => api.wsUrl(path), onOpen: (ws) => { sender.ready = false; ws.send(sender.hello()); },
    whyRefused: patient ? invitationGone() : null });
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
        { ttl_s: Number($("invite-ttl").value), scopes: ["ingest", "stream", "finish"] });
      $("invite-link").value = patientLink(inv);
      $("invite-warning").hidden = !inv.link_warning;
      $("invite-warning").textContent = inv.link_warning ? `⚠ Warning: ${inv.link_warning}.` : "";
      $("invite-result").hidden = false;
      $("invite-link").select();
    } catch (err) {
      $("invite-error").textContent = `The link could not be made: ${err.detail || err.message}`;
    }
  };
}

/** The server's link (on --public-url; the invite in the fragment) with this page's exercise and
 * bands added to the fragment, so the whole link's secret part never reaches a server log. */
function patientLink(inv) {
  const url = new URL(inv.link || `${location.origin}/live#${new URLSearchParams({ session: inv.session_id, invite: inv.token })}`);
  const f = new URLSearchParams(url.hash.slice(1));
  f.set("exercise", state.exercise);
  const t = formatTargets(state.targets);
  if (t) f.set("targets", t);
  url.hash = f.toString();
  return url.toString();
}

/** A patient ends their session: the page says so on the socket (`{"type": "finish"}`, sent before
 * the close), so the server stops and summarises it at once; a bare close would only pause it for
 * the resume grace (a network drop looks the same). */
function finish() {
  if (stream) stream.send(JSON.stringify({ type: "finish" }));
  stopAll();
  $("finish").hidden = true;
  state.streamState = "finished";
  state.statusText = FINISHED;
  $("status").textContent = "Finished";
  $("status").dataset.state = "ended";
}

async function start() {
  stopAll();
  state.cameraProblem = null;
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
  if (patient) {
    sel.disabled = true; // a patient's link: their own webcam only
    document.body.classList.add("patient");
    const ex = EXERCISES[state.exercise];
    $("p-title").textContent = ex.label;
    $("instruction").textContent = `${ex.instruction} Stop if it hurts.`;
    document.title = `${ex.label} · your exercise`;
  }
  sel.onchange = () => { state.source = sel.value; updateUrl(); start(); };
  $("reset-reps").onclick = () => {
    state.reps.base = state.latest ? state.latest.reps : null;
    state.reps.count = 0;
    state.reps.lastRom = null;
    state.renderedSeq = null;
  };
  if (patient) {
    $("finish").hidden = false;
    $("finish").onclick = finish;
  }
  updateUrl();
  if (!patient) {
    const who = await signIn(api, $("key-dialog"));
    state.role = who.role; // a clinician's own webcam is a preview (never recorded)
    if (who.role === "clinician" || who.role === "admin") inviteDialog();
  }
  requestAnimationFrame(render);
  await start();
}

main().catch((err) => banner(`The page failed to start: ${err.message}`, true));
window.nowS = nowS;
