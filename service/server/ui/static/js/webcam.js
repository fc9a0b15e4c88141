// The patient's own webcam: MediaPipe Pose in the browser (landmarks only leave the device),
// or, where the model cannot run, JPEG frames to the server (docs/protocol.md "Ingest",
// "Browser camera").
//
// - Both senders take the UNMIRRORED camera image; only the page's display is mirrored.
// - Capture time `t` is float64 seconds on the page's clock (performance.timeOrigin +
//   performance.now()), strictly increasing; the angle frames come back with the same `t`,
//   so `nowS() - frame.t` is the page's own capture-to-render delay.
// - MediaPipe: npm @mediapipe/pose 0.5.1675469404, served from /vendor/mediapipe-pose/, with
//   `useCpuInference` (WASM/XNNPACK; WebGL would be software-rendered in headless browsers).

import { encode } from "/vendor/msgpack/index.mjs";

export const nowS = () => (performance.timeOrigin + performance.now()) / 1000;

export async function openWebcam(video, { width = 640, height = 360 } = {}) {
  if (!navigator.mediaDevices?.getUserMedia) throw new Error("this browser gives no camera access");
  const media = await navigator.mediaDevices.getUserMedia({ video: { width, height }, audio: false });
  video.srcObject = media;
  video.muted = true;
  video.playsInline = true;
  await video.play();
  if (!video.videoWidth) await new Promise((r) => video.addEventListener("loadeddata", r, { once: true }));
  return media;
}

function loadScript(src) {
  return new Promise((resolve, reject) => {
    const s = document.createElement("script");
    s.src = src;
    s.onload = resolve;
    s.onerror = () => reject(new Error(`could not load ${src}`));
    document.head.append(s);
  });
}

function withTimeout(promise, ms, what) {
  return Promise.race([promise, new Promise((_, reject) =>
    setTimeout(() => reject(new Error(`${what} took longer than ${ms / 1000} s`)), ms))]);
}

/** MediaPipe Pose running in this page. `results` (onResults) carry world and image landmarks. */
export class BrowserPose {
  constructor({ modelComplexity = 1 } = {}) {
    this.modelComplexity = modelComplexity;
    this.pose = null;
    this._pending = null;
  }

  async init(timeoutMs = 30000) {
    if (typeof WebAssembly !== "object") throw new Error("this browser cannot run WebAssembly");
    await loadScript("/vendor/mediapipe-pose/pose.js");
    const pose = new window.Pose({ locateFile: (f) => `/vendor/mediapipe-pose/${f}` });
    pose.setOptions({ modelComplexity: this.modelComplexity, smoothLandmarks: false, enableSegmentation: false,
      selfieMode: false, minDetectionConfidence: 0.5, minTrackingConfidence: 0.5, useCpuInference: true });
    pose.onResults((r) => { if (this._pending) { this._pending(r); this._pending = null; } });
    await withTimeout(pose.initialize(), timeoutMs, "loading the pose model");
    this.pose = pose;
  }

  /** One estimate of the current video frame. */
  async estimate(video) {
    const done = new Promise((resolve) => { this._pending = resolve; });
    await this.pose.send({ image: video });
    return done;
  }

  close() { if (this.pose) this.pose.close(); }
}

const f32bin = (arr) => new Uint8Array(Float32Array.from(arr).buffer);

/** The ingest `frames` message for one MediaPipe result (docs/protocol.md, kind landmarks). */
export function landmarkMessage(t, results) {
  const world = results.poseWorldLandmarks;
  if (!world || world.length !== 33) return encode({ t, world: null });
  const image = results.poseLandmarks || [];
  const msg = {
    t,
    world: f32bin(world.flatMap((p) => [p.x, p.y, p.z])),
    visibility: f32bin(world.map((p) => p.visibility ?? 1)),
  };
  if (image.length === 33) msg.image = f32bin(image.flatMap((p) => [p.x, p.y, p.visibility ?? 1]));
  return encode(msg);
}

/**
 * Runs MediaPipe on `video` as fast as it can and sends landmark frames on `stream` once the
 * server said `ready`. Reports each result to `onResult(results, t)` (for the overlay).
 */
export class LandmarkSender {
  constructor(stream, pose, video, { onResult = () => {} } = {}) {
    Object.assign(this, { stream, pose, video, onResult });
    this.ready = false;
    this.running = false;
    this.sent = 0;
    this.sentBytes = 0;
    this.estimates = [];
    this.lastT = 0;
  }

  hello() {
    return JSON.stringify({ type: "hello", protocol: 1, kind: "landmarks", estimator: "browser-mediapipe",
      image_size: [this.video.videoWidth, this.video.videoHeight] });
  }

  async run() {
    this.running = true;
    while (this.running) {
      let t = nowS();
      if (t <= this.lastT) t = this.lastT + 1e-6;
      const results = await this.pose.estimate(this.video);
      this.lastT = t;
      this.estimates.push(performance.now());
      this.onResult(results, t);
      if (this.ready) {
        const msg = landmarkMessage(t, results);
        if (this.stream.send(msg)) { this.sent += 1; this.sentBytes += msg.byteLength; }
      }
      await new Promise((r) => setTimeout(r, 0));
    }
  }

  stop() { this.running = false; }

  /** Pose estimates per second over the last 2 s. */
  get fps() {
    const now = performance.now();
    this.estimates = this.estimates.filter((x) => x > now - 2000);
    return this.estimates.length / 2;
  }
}

/** Sends the camera as JPEG (at most 640 px wide) at up to `fps`, never queueing behind the server. */
export class JpegSender {
  constructor(stream, video, { fps = 15, quality = 0.7 } = {}) {
    Object.assign(this, { stream, video, fps, quality });
    this.canvas = document.createElement("canvas");
    this.ready = false;
    this.sent = 0;
    this.sentBytes = 0;
    this.timer = null;
    this.lastT = 0;
  }

  hello() { return JSON.stringify({ type: "hello", protocol: 1 }); }

  run() {
    const busy = { v: false };
    this.timer = setInterval(async () => {
      if (!this.ready || busy.v || this.stream.bufferedAmount > 256 * 1024 || !this.video.videoWidth) return;
      busy.v = true;
      try {
        const scale = Math.min(1, 640 / this.video.videoWidth);
        this.canvas.width = Math.round(this.video.videoWidth * scale);
        this.canvas.height = Math.round(this.video.videoHeight * scale);
        let t = nowS();
        if (t <= this.lastT) t = this.lastT + 1e-6;
        this.lastT = t;
        this.canvas.getContext("2d").drawImage(this.video, 0, 0, this.canvas.width, this.canvas.height);
        const blob = await new Promise((r) => this.canvas.toBlob(r, "image/jpeg", this.quality));
        const msg = encode({ t, jpeg: new Uint8Array(await blob.arrayBuffer()) });
        if (this.stream.send(msg)) { this.sent += 1; this.sentBytes += msg.byteLength; }
      } finally {
        busy.v = false;
      }
    }, 1000 / this.fps);
  }

  stop() { clearInterval(this.timer); }
}
