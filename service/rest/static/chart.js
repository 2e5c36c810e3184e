// Line charts in plain SVG: points [x, y] against env steps, decimated for drawing.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const MAX_DRAWN = 800;
const PAD = { left: 44, right: 22, top: 8, bottom: 26 };

function svgElement(name, attributes) {
  const element = document.createElementNS(SVG, name);
  for (const [key, value] of Object.entries(attributes)) element.setAttribute(key, value);
  return element;
}

// Every stride-th point, each bucket's extremes kept so that a spike is never lost.
function decimate(points) {
  if (points.length <= MAX_DRAWN) return points;
  const stride = Math.ceil(points.length / (MAX_DRAWN / 2));
  const out = [];
  for (let i = 0; i < points.length; i += stride) {
    const bucket = points.slice(i, i + stride);
    let lo = bucket[0];
    let hi = bucket[0];
    for (const p of bucket) {
      if (p[1] < lo[1]) lo = p;
      if (p[1] > hi[1]) hi = p;
    }
    out.push(...(lo[0] <= hi[0] ? [lo, hi] : [hi, lo]));
  }
  out.push(points[points.length - 1]);
  return out;
}

function tickLabel(value) {
  const a = Math.abs(value);
  if (a >= 1e6) return `${(value / 1e6).toFixed(1)}M`;
  if (a >= 1e4) return `${(value / 1e3).toFixed(0)}k`;
  if (a >= 100 || Number.isInteger(value)) return value.toFixed(0);
  return value.toFixed(2);
}

function drawChart(svg, points, options = {}) {
  const width = svg.clientWidth || 330;
  const height = svg.clientHeight || 200;
  svg.setAttribute("viewBox", `0 0 ${width} ${height}`);
  svg.replaceChildren();
  svg.dataset.points = String(points.length);
  if (points.length === 0) {
    const text = svgElement("text", { x: width / 2, y: height / 2, "text-anchor": "middle" });
    text.textContent = options.empty || "not logged yet";
    svg.appendChild(text);
    return;
  }
  const xs = points.map((p) => p[0]);
  const ys = points.map((p) => p[1]);
  const x0 = Math.min(...xs, 0);
  const x1 = Math.max(...xs, x0 + 1);
  let y0 = options.yMin ?? Math.min(...ys);
  let y1 = options.yMax ?? Math.max(...ys);
  if (y1 - y0 < 1e-9) {
    // A flat series (no violations yet): drawn from zero, not around itself.
    y0 = Math.min(y0, 0);
    y1 = Math.max(y1, y0 + 1);
  }
  const w = width - PAD.left - PAD.right;
  const h = height - PAD.top - PAD.bottom;
  const sx = (x) => PAD.left + ((x - x0) / (x1 - x0)) * w;
  const sy = (y) => PAD.top + (1 - (y - y0) / (y1 - y0)) * h;
  for (let i = 0; i <= 4; i++) {
    const yv = y0 + ((y1 - y0) * i) / 4;
    svg.appendChild(svgElement("line", {
      x1: PAD.left, x2: PAD.left + w, y1: sy(yv), y2: sy(yv), stroke: "#e6e8ec",
    }));
    const label = svgElement("text", { x: PAD.left - 4, y: sy(yv) + 3, "text-anchor": "end" });
    label.textContent = tickLabel(yv);
    svg.appendChild(label);
  }
  for (const xv of [x0, (x0 + x1) / 2, x1]) {
    const label = svgElement("text", { x: sx(xv), y: height - 10, "text-anchor": "middle" });
    label.textContent = tickLabel(xv);
    svg.appendChild(label);
  }
  const drawn = decimate(points);
  const path = drawn.map((p) => `${sx(p[0]).toFixed(1)},${sy(p[1]).toFixed(1)}`).join(" ");
  svg.appendChild(svgElement("polyline", {
    points: path, fill: "none", stroke: options.color || "#2a6fdb", "stroke-width": 1.8,
    class: "series",
  }));
  if (drawn.length <= 60) {
    for (const p of drawn) {
      svg.appendChild(svgElement("circle", {
        cx: sx(p[0]), cy: sy(p[1]), r: 2.4, fill: options.color || "#2a6fdb",
      }));
    }
  }
}
