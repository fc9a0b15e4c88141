// Channels and exercises: which joints a screen shows, and how a channel is labelled.
//
// Channel names are the stream hello's (OpenSim-style: `knee_angle_r`, `hip_flexion_l`, ...);
// a *joint* here is the name without its side suffix (`knee_angle`), so one target band
// applies to both sides. Angles are degrees, positive as the hello's `positive` says.

export const EXERCISES = {
  squat: { label: "Squats", joints: ["knee_angle", "hip_flexion"], targets: { knee_angle: [80, 100] },
    instruction: "Face the camera, whole body in view. Bend your knees until the screen says IN RANGE, then stand up." },
  sit_to_stand: { label: "Sit to stand", joints: ["knee_angle", "hip_flexion"], targets: {},
    instruction: "Sit on a chair side-on to the camera. Stand up fully, then sit down again slowly." },
  knee_extension: { label: "Seated knee extension", joints: ["knee_angle"], targets: { knee_angle: [0, 10] },
    instruction: "Sit side-on to the camera. Straighten your knee until the screen says IN RANGE, then lower it." },
  shoulder_flexion: { label: "Shoulder flexion", joints: ["arm_flex"], targets: { arm_flex: [150, 180] },
    instruction: "Stand side-on to the camera. Raise your straight arm forwards and up, then lower it." },
  shoulder_abduction: { label: "Shoulder abduction", joints: ["arm_add"], targets: {},
    instruction: "Face the camera. Raise your straight arm out to the side and up, then lower it." },
  elbow_flexion: { label: "Elbow flexion", joints: ["elbow_flex"], targets: { elbow_flex: [120, 150] },
    instruction: "Stand side-on to the camera. Bend your elbow to bring your hand to your shoulder, then straighten it." },
  gait: { label: "Walking", joints: ["knee_angle", "hip_flexion", "ankle_angle"], targets: {},
    instruction: "Walk across the camera's view at your usual pace, from one side to the other." },
  trunk: { label: "Trunk", joints: ["lumbar_extension", "lumbar_bending", "lumbar_rotation"], targets: {},
    instruction: "Face the camera. Bend and turn your trunk slowly, as your clinician showed you." },
};

export function jointOf(name) { return name.replace(/_(r|l)$/, ""); }
export function sideOf(name) {
  const m = name.match(/_(r|l)$/);
  return m ? (m[1] === "r" ? "right" : "left") : null;
}

/** A channel's label in parts: `name` ("Hip flexion"), `qualifier` (what the label's last bracket
 * says: "thigh to gravity-levelled pelvis", or ""), `side` ("right" | "left" | null), `full`
 * ("Hip flexion, right") and `short` ("Hip flexion"). A side the label names already is not
 * repeated, and a bracket is never split from its partner. */
export function labelOf(channel) {
  const side = sideOf(channel.name);
  let text = (channel.label || channel.name).trim();
  let qualifier = "";
  const last = () => text.match(/^(.*?)\s*\(([^()]*)\)\s*$/); // "name (inside)": [_, name, inside]
  let m = last();
  if (m && m[1] && ["right", "left"].includes(m[2].trim().toLowerCase())) { // "... (right)"
    text = m[1];
    m = last();
  }
  if (m && m[1]) { text = m[1]; qualifier = m[2].trim(); }
  const named = side && new RegExp(`\\b${side}\\b`, "i").test(text);
  return { name: text, qualifier, side, short: text, full: side && !named ? `${text}, ${side}` : text };
}

/** The hello's channels that belong to `joints`, in the order of `joints`, right before left. */
export function channelsFor(hello, joints) {
  const out = [];
  for (const joint of joints) {
    for (const suffix of ["_r", "_l", ""]) {
      const i = hello.channels.findIndex((c) => c.name === joint + suffix);
      if (i >= 0) out.push({ index: i, ...hello.channels[i] });
    }
  }
  return out;
}

/** Words for how far a channel can be trusted (shown beside its number, never colour alone). */
export function trustOf(channel, hello) {
  if (channel.role === "informational") return { cls: "info", text: "informational" };
  if (!channel.clinical) {
    const status = hello.table ? hello.table.status : "unknown";
    return { cls: "unvalidated", text: `not validated (${status})` };
  }
  return { cls: "clinical", text: "" };
}

/** `targets` in a URL: `knee_angle:80-100,arm_flex:150-180` <-> {knee_angle: [80, 100], ...}. */
export function parseTargets(text) {
  const out = {};
  for (const part of (text || "").split(",")) {
    const m = part.trim().match(/^([a-z_]+):(-?\d+(?:\.\d+)?)-(-?\d+(?:\.\d+)?)$/);
    if (m && Number(m[2]) < Number(m[3])) out[m[1]] = [Number(m[2]), Number(m[3])];
  }
  return out;
}

export function formatTargets(targets) {
  return Object.entries(targets).map(([j, [lo, hi]]) => `${j}:${lo}-${hi}`).join(",");
}

/** "inside" | "below" | "above" | null (no target or no value). */
export function bandState(value, band) {
  if (!band || !Number.isFinite(value)) return null;
  if (value < band[0]) return "below";
  if (value > band[1]) return "above";
  return "inside";
}

export const BAND_WORDS = { inside: "IN RANGE", below: "BELOW TARGET", above: "ABOVE TARGET" };
/** The same in one or two words, for a narrow card whose next line says "target 80–100°". */
export const BAND_SHORT = { inside: "IN RANGE", below: "BELOW", above: "ABOVE" };

export function fmt(value, digits = 0) {
  return Number.isFinite(value) ? value.toFixed(digits) : "—";
}
