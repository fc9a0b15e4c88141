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
// `onOpen(ws)` may send a client hello (ingest / camera sockets).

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

export class AngleStream extends EventTarget {
  /**
   * @param {{url: () => Promise<string>, onOpen?: (ws: WebSocket) => void, stallMs?: number}} opts
   */
  constructor({ url, onOpen = null, stallMs = 1500 }) {
    super();
    this.url = url;
    this.onOpen = onOpen;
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

  async _connect() {
    if (this.stopped) return;
    this._status(this.reconnects ? "reconnecting" : "connecting",
      this.reconnects ? "Connection lost, reconnecting…" : "Connecting…");
    let url;
    try {
      url = await this.url();
    } catch (err) {
      const refused = err.status === 401 || err.status === 403;
      this._status(refused ? "refused" : "reconnecting",
        refused ? `Not allowed: ${err.detail}` : "Server not reachable, retrying…");
      return this._retry();
    }
    const ws = new WebSocket(url);
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    ws.onopen = () => {
      this.lastFrameAt = performance.now();
      if (this.onOpen) this.onOpen(ws);
    };
    ws.onmessage = (ev) => this._message(ev.data);
    ws.onclose = (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      this.hello = null;
      if (this.stopped) return;
      if (ev.code === 1001 && this._ended) {
        this._status("ended", `The stream ended: ${this._ended}`);
      } else if (ev.code === 1008) {
        this._status("refused", `Refused by the server: ${ev.reason || "not allowed"}`);
      } else {
        this._status("reconnecting", ev.code === 1013
          ? `The server asked us to wait: ${ev.reason || "try again later"}`
          : "Connection lost, reconnecting…");
      }
      this._retry();
    };
  }

  _retry() {
    if (this.stopped) return;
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
