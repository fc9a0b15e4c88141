// The estimator's 2D skeleton over the camera image (MediaPipe Pose's 33 landmarks).
//
// `points` are [x, y, confidence] triples in the image's pixels (server preview `kp`) or,
// with `normalised`, in 0..1 of the image (MediaPipe in the browser). The canvas is sized
// to the element it covers; mirroring is left to CSS (a mirrored video gets a mirrored canvas).

export const POSE_CONNECTIONS = [
  [11, 12], [11, 13], [13, 15], [12, 14], [14, 16], [11, 23], [12, 24], [23, 24],
  [23, 25], [25, 27], [27, 29], [29, 31], [27, 31], [24, 26], [26, 28], [28, 30], [30, 32], [28, 32],
  [15, 17], [15, 19], [15, 21], [16, 18], [16, 20], [16, 22], [0, 11], [0, 12],
];
const RIGHT = new Set([12, 14, 16, 18, 20, 22, 24, 26, 28, 30, 32]);

/** Draw `points` (flat [x0, y0, c0, x1, ...]) for an image of `size` [w, h] onto `canvas`. */
export function drawSkeleton(canvas, points, size, { normalised = false, minConfidence = 0.3 } = {}) {
  const ctx = canvas.getContext("2d");
  const w = canvas.clientWidth;
  const h = canvas.clientHeight;
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  ctx.clearRect(0, 0, w, h);
  if (!points || !size) return;
  // the image is letterboxed into the element (object-fit: contain)
  const scale = normalised ? Math.min(w / size[0], h / size[1]) : Math.min(w / size[0], h / size[1]);
  const ox = (w - size[0] * scale) / 2;
  const oy = (h - size[1] * scale) / 2;
  const px = (i) => ox + (normalised ? points[3 * i] * size[0] : points[3 * i]) * scale;
  const py = (i) => oy + (normalised ? points[3 * i + 1] * size[1] : points[3 * i + 1]) * scale;
  const ok = (i) => Number.isFinite(points[3 * i]) && !(points[3 * i + 2] < minConfidence);
  ctx.lineWidth = Math.max(3, w / 250);
  for (const [a, b] of POSE_CONNECTIONS) {
    if (!ok(a) || !ok(b)) continue;
    ctx.strokeStyle = RIGHT.has(a) && RIGHT.has(b) ? "#ff9f43" : "#54a0ff";
    ctx.beginPath();
    ctx.moveTo(px(a), py(a));
    ctx.lineTo(px(b), py(b));
    ctx.stroke();
  }
  ctx.fillStyle = "#ffffff";
  for (let i = 0; i < points.length / 3; i += 1) {
    if (!ok(i)) continue;
    ctx.beginPath();
    ctx.arc(px(i), py(i), ctx.lineWidth, 0, 2 * Math.PI);
    ctx.fill();
  }
}

export function clearSkeleton(canvas) {
  canvas.getContext("2d").clearRect(0, 0, canvas.width, canvas.height);
}
