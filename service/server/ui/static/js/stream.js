// One angle stream over a WebSocket (docs/protocol.md), with reconnection and stall detection.
//
// Events (all CustomEvent, data in `detail`):
//   "hello"  {hello}   the stream's layout; re-read channels on every one (after a reconnect too)
//   "frame"  {frame}   a decoded frame: {seq, t, sent_ms, age_ms, valid, reason, reps,
//                      angles: Float32Array in hello order (NaN = undefined), kp, recv_ms}
//   "message" {msg}    any other JSON message (ready, ack, error, end)
//   "status" {state, text}  state: "connecting" | "live" | "stalled" | "reconnecting" | "ended"
//                      | "refused"; text says it in words for the screen.
// `url` is an async function giving a fresh ws:// URL each time (tickets are single use);
// `onOpen(ws)` may send a client hello (ingest / camera sockets). A refused handshake reaches a
// browser as a bare 1006, the same as a lost network: `whyRefused()` (optional, async) is asked
// after a socket that never opened closed; a text it returns means "refused, not lost" (e.g. an
// invite that no longer works while the server answers) and is shown once, never retried.
//
// Reconnection follows docs/protocol.md "Close codes and refusals": only 1001 (the stream ended:
// it may come back), 1006 and other network losses, 1011 (a server fault, after a pause) and 1013
// (try again) are retried. 1000 (the session is over), 1008 (a refused hello, a revoked key, an
// expired or revoked invite, a link taken over by another device) and 1009, and a ticket refused
// with 401/403/404, are shown ONCE, with what to do, and never retried: `refusal` then holds
// {code, reason, text} and the state stays "ended" or "refused".

import { Decoder } from "/vendor/msgpack/index.mjs";

const decoder = new Decoder();

export function decodeFrame(data) {
  const obj = decoder.decode(new Uint8Array(data));
  if (obj.angles instanceof Uint8Array) {
    // a msgpack bin may be unaligned: copy before viewing it as float32
    obj.angles = new Float32Array(obj.angles.slice().buffer);
  } else if (Array.isArray(obj.angles)) {
    obj.angles = Float32Array.from(obj.angles, (v) => (v === null ? NaN : v));
  }
  if (obj.kp instanceof Uint8Array) obj.kp = new Float32Array(obj.kp.slice().buffer);
  else if (Array.isArray(obj.kp)) obj.kp = Float32Array.from(obj.kp, (v) => (v === null ? NaN : v));
  return obj;
}

/** Close codes a page reconnects after (docs/protocol.md "Close codes and refusals"). */
export const RETRIED = new Set([1001, 1005, 1006, 1011, 1012, 1013]);

/** What a person can do about a refusal, from its reason (the table's last column, in words). */
export function whatToDo(reason) {
  const r = (reason || "").toLowerCase();
  if (r.includes("invite") || r.includes("link")) {
    if (r.includes("another") || r.includes("taken over")) {
      return "This link was opened on another device. Carry on there, or reload this page to continue here.";
    }
    return "Ask your clinician for a new link.";
  }
  if (r.includes("taken over") || r.includes("another device") || r.includes("another connection")) {
    return "It was opened on another device. Carry on there, or reload this page to continue here.";
  }
  if (r.includes("key") || r.includes("ticket")) return "Sign in again with another key (reload the page).";
  if (r.includes("role") || r.includes("may not")) {
    return "This key's role may not do this: sign in with a key that may (reload the page).";
  }
  if (r.includes("hello") || r.includes("protocol") || r.includes("table")) {
    return "The page and the server disagree; reload the page, and tell your administrator if it persists.";
  }
  return "Reload the page to try again.";
}

/** How a closed socket is handled: {retry, state, text}. `ended`: the stream's `end` reason. */
export function onClosed(code, reason, ended = null) {
  const why = reason || ended || "";
  if (code === 1000) {
    return { retry: false, state: "ended",
      text: `The session is over${why ? `: ${why}` : ""}. Its summary is on the Sessions page.` };
  }
  if (code === 1008) {
    return { retry: false, state: "refused",
      text: `Refused by the server: ${why || "not allowed"}. ${whatToDo(why)}` };
  }
  if (code === 1009) {
    return { retry: false, state: "refused",
      text: `The server refused a message as too large: ${why}. Reload the page; tell your administrator if it persists.` };
  }
  if (code === 1001 && ended) {
    return { retry: true, state: "ended", text: `The stream ended: ${ended}. Waiting for it to come back…` };
  }
  if (code === 1013) {
    return { retry: true, state: "reconnecting", text: `The server asked us to wait: ${why || "try again later"}` };
  }
  if (code === 1011) {
    return { retry: true, state: "reconnecting", text: `Server error: ${why || "unknown"}; retrying after a pause…` };
  }
  return { retry: RETRIED.has(code) || code < 1000 || code >= 1014, state: "reconnecting",
    text: "Connection lost, reconnecting…" };
}

export class AngleStream extends EventTarget {
  /**
   * @param {{url: () => Promise<string>, onOpen?: (ws: WebSocket) => void, stallMs?: number}} opts
   */
  constructor({ url, onOpen = null, stallMs = 1500, whyRefused = null }) {
    super();
    this.url = url;
    this.onOpen = onOpen;
    this.whyRefused = whyRefused;
    this.stallMs = stallMs;
    this.ws = null;
    this.hello = null;
    this.state = "idle";
    this.lastFrameAt = 0;
    this.retryMs = 500;
    this.stopped = true;
    this.frames = 0;
    this.gaps = 0;
    this.lastSeq = null;
    this.reconnects = 0;
    this.hellos = 0;
    this.attempts = 0; // connections tried (tickets asked for, or sockets opened)
    this.refusal = null; // {code, reason, text}: refused or over; never retried
    this._refusedWith = null; // the reason of an `error` (seq null) before a close
    this._timer = null;
  }

  start() {
    this.stopped = false;
    this._connect();
    this._timer = setInterval(() => this._checkStall(), 250);
  }

  stop() {
    this.stopped = true;
    clearInterval(this._timer);
    if (this.ws) this.ws.close(1000, "page closed");
    this.ws = null;
  }

  send(data) {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) {
      this.ws.send(data);
      return true;
    }
    return false;
  }

  get bufferedAmount() { return this.ws ? this.ws.bufferedAmount : 0; }

  _emit(type, detail) { this.dispatchEvent(new CustomEvent(type, { detail })); }

  _status(state, text) {
    if (state === this.state && state !== "reconnecting") return;
    this.state = state;
    this._emit("status", { state, text });
  }

  /** Refused or over: say so once, then never reconnect (the page decides what comes next). */
  _halt(code, reason, state, text) {
    this.refusal = { code, reason, text };
    clearInterval(this._timer);
    this._status(state, text);
  }

  async _connect() {
    if (this.stopped || this.refusal) return;
    this.attempts += 1;
    if (!this.reconnects) this._status("connecting", "Connecting…");
    let url;
    try {
      url = await this.url();
    } catch (err) {
      if ([401, 403, 404].includes(err.status)) {
        const what = err.status === 401 ? "Sign in again with a valid key (reload the page)." : whatToDo(err.detail);
        return this._halt(err.status, err.detail, "refused", `Not allowed: ${err.detail}. ${what}`);
      }
      this._status("reconnecting", "Server not reachable, retrying…");
      return this._retry();
    }
    this._refusedWith = null;
    this._ended = null;
    const ws = new WebSocket(url);
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    let opened = false;
    ws.onopen = () => {
      opened = true;
      this.lastFrameAt = performance.now();
      if (this.onOpen) this.onOpen(ws);
    };
    ws.onmessage = (ev) => this._message(ev.data);
    ws.onclose = async (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      this.hello = null;
      if (this.stopped) return;
      if (!opened && ev.code === 1006 && this.whyRefused) {
        let why = null;
        try { why = await this.whyRefused(); } catch { why = null; }
        if (this.stopped) return;
        if (why) return this._halt(1006, why, "refused", why);
      }
      const next = onClosed(ev.code, ev.reason || this._refusedWith, this._ended);
      if (!next.retry) return this._halt(ev.code, ev.reason || this._refusedWith || this._ended, next.state, next.text);
      this._status(next.state, next.text);
      if (ev.code === 1011) this.retryMs = Math.max(this.retryMs, 2000);
      this._retry();
    };
  }

  _retry() {
    if (this.stopped || this.refusal) return;
    this.reconnects += 1;
    const wait = this.retryMs;
    this.retryMs = Math.min(this.retryMs * 2, 5000);
    setTimeout(() => this._connect(), wait);
  }

  _message(data) {
    if (typeof data === "string") {
      const msg = JSON.parse(data);
      if (msg.type === "hello") {
        this.hello = msg;
        this.hellos += 1;
        this.lastSeq = null;
        this.retryMs = 500;
        this._emit("hello", { hello: msg });
      } else {
        if (msg.type === "end") this._ended = msg.reason || "ended";
        if (msg.type === "error" && msg.seq === null) this._refusedWith = msg.reason || null;
        this._emit("message", { msg });
      }
      return;
    }
    const frame = decodeFrame(data);
    if (frame.type !== "frame" || !this.hello) return;
    frame.recv_ms = Date.now();
    if (this.lastSeq !== null && frame.seq > this.lastSeq + 1) this.gaps += frame.seq - this.lastSeq - 1;
    this.lastSeq = frame.seq;
    this.frames += 1;
    this.lastFrameAt = performance.now();
    this._status("live", "Live");
    this._emit("frame", { frame });
  }

  _checkStall() {
    if (this.state === "live" && performance.now() - this.lastFrameAt > this.stallMs) {
      this._status("stalled", "No data from the stream: it has stalled. Waiting for it…");
    }
  }
}
