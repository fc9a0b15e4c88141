// The screens' one visual language for sides: colour means side (right orange, left blue,
// central grey) and the line style repeats it (right solid, left dashed, central dotted), as
// on /live (chart.js) and the kiosk. Words name both, so colour is never the only cue.

export const SIDES = ["right", "left", "central"];

/** CSS colours on the dark screen theme (app.css --r / --l). */
export const SIDE_COLOURS = { right: "#ff9f43", left: "#54a0ff", central: "#e0e0e0" };

/** The same colours as "r,g,b" for translucent fills (SD bands). */
export const SIDE_RGB = { right: "255,159,67", left: "84,160,255", central: "224,224,224" };

/** uPlot dash patterns (px). */
export const SIDE_DASH = { right: [], left: [12, 7], central: [3, 5] };

export const SIDE_COLOUR_WORDS = { right: "orange", left: "blue", central: "grey" };
export const SIDE_LINE_WORDS = { right: "solid line", left: "dashed line", central: "dotted line" };

/** "right" | "left" | "central" from an OpenSim-style channel name (`knee_angle_r`). */
export function sideKey(name) {
  const m = /_(r|l)$/.exec(name);
  return m ? (m[1] === "r" ? "right" : "left") : "central";
}

/** "orange solid line" etc.: how a side is drawn, in words. */
export function sideLook(side) {
  return `${SIDE_COLOUR_WORDS[side]} ${SIDE_LINE_WORDS[side]}`;
}

/** The legend sentence of a plot whose colours are sides. */
export const SIDE_LEGEND = "Colour = side, as on the live screen and the kiosk: right orange solid line, " +
  "left blue dashed line, central grey dotted line.";
