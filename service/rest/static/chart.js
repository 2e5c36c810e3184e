// Line charts in plain SVG: points [x, y] against env steps, decimated for drawing (the
// numbers themselves are kept whole); several series, bands of mean +- 1 std, a legend.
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

// One series: its points, as drawChart has always drawn them.
function drawChart(svg, points, options = {}) {
  drawSeries(svg, [{ points, color: options.color || "#2a6fdb" }], options);
}

// The band's outline, thinned like decimate: each bucket of steps keeps its lowest low
// and its highest high, so the band drawn is never narrower than the numbers.
function decimateBand(band) {
  if (band.length <= MAX_DRAWN) return band;
  const stride = Math.ceil(band.length / (MAX_DRAWN / 2));
  const out = [];
  for (let i = 0; i < band.length; i += stride) {
    const bucket = band.slice(i, i + stride);
    const lo = Math.min(...bucket.map((b) => b[1]));
    const hi = Math.max(...bucket.map((b) => b[2]));
    out.push([bucket[0][0], lo, hi], [bucket[bucket.length - 1][0], lo, hi]);
  }
  return out;
}

// Several series in one chart: each { points: [[x, y]], color, band?: [[x, lo, hi]],
// dash? }. A band (mean +- 1 std) is shaded under its line.
function drawSeries(svg, series, options = {}) {
  const width = svg.clientWidth || 330;
  const height = svg.clientHeight || 200;
  svg.setAttribute("viewBox", `0 0 ${width} ${height}`);
  svg.replaceChildren();
  const drawnSeries = series.filter((s) => s.points.length > 0);
  svg.dataset.points = String(drawnSeries.reduce((n, s) => n + s.points.length, 0));
  svg.dataset.series = String(drawnSeries.length);
  svg.dataset.bands = String(drawnSeries.filter((s) => s.band && s.band.length).length);
  if (drawnSeries.length === 0) {
    const text = svgElement("text", { x: width / 2, y: height / 2, "text-anchor": "middle" });
    text.textContent = options.empty || "not logged yet";
    svg.appendChild(text);
    return;
  }
  // Loops, not Math.min(...values): twenty long series are more arguments than a call takes.
  let [xMax, yLo, yHi] = [-Infinity, Infinity, -Infinity];
  let xMin = 0;
  for (const s of drawnSeries) {
    for (const p of s.points) {
      xMin = Math.min(xMin, p[0]); xMax = Math.max(xMax, p[0]);
      yLo = Math.min(yLo, p[1]); yHi = Math.max(yHi, p[1]);
    }
    for (const b of s.band || []) { yLo = Math.min(yLo, b[1]); yHi = Math.max(yHi, b[2]); }
  }
  const x0 = xMin;
  const x1 = Math.max(xMax, x0 + 1);
  let y0 = options.yMin ?? yLo;
  let y1 = options.yMax ?? yHi;
  if (y1 - y0 < 1e-9) {
    // A flat series (no violations yet): drawn from zero, not around itself.
    y0 = Math.min(y0, 0);
    y1 = Math.max(y1, y0 + 1);
  }
  const w = width - PAD.left - PAD.right;
  const h = height - PAD.top - PAD.bottom;
  const sx = (x) => PAD.left + ((x - x0) / (x1 - x0)) * w;
  // Clipped to the axes: a band of mean + std may reach past a fixed range (success 1).
  const sy = (y) => PAD.top + (1 - (Math.min(Math.max(y, y0), y1) - y0) / (y1 - y0)) * h;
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
  const xy = (x, y) => `${sx(x).toFixed(1)},${sy(y).toFixed(1)}`;
  for (const s of drawnSeries) {
    if (!s.band || s.band.length === 0) continue;
    const band = decimateBand(s.band);
    const outline = [...band.map((b) => xy(b[0], b[2])), ...[...band].reverse().map((b) => xy(b[0], b[1]))];
    svg.appendChild(svgElement("polygon", {
      points: outline.join(" "), fill: s.color, "fill-opacity": 0.18, stroke: "none", class: "band",
    }));
  }
  for (const s of drawnSeries) {
    const drawn = decimate(s.points);
    const line = { points: drawn.map((p) => xy(p[0], p[1])).join(" "), fill: "none",
      stroke: s.color, "stroke-width": 1.8, class: "series" };
    if (s.dash) line["stroke-dasharray"] = s.dash;
    svg.appendChild(svgElement("polyline", line));
    if (drawn.length <= 60) {
      for (const p of drawn) {
        svg.appendChild(svgElement("circle", { cx: sx(p[0]), cy: sy(p[1]), r: 2.4, fill: s.color }));
      }
    }
  }
}

// A legend for the series of a set of charts: a swatch (the band, the line) and a label.
function drawLegend(element, entries) {
  element.replaceChildren(...entries.map((entry) => {
    const item = document.createElement("li");
    const swatch = svgElement("svg", { width: 26, height: 12, class: "swatch" });
    if (entry.band) {
      swatch.appendChild(svgElement("rect", { x: 0, y: 1, width: 26, height: 10, fill: entry.color, "fill-opacity": 0.18 }));
    }
    const line = { x1: 0, x2: 26, y1: 6, y2: 6, stroke: entry.color, "stroke-width": 2 };
    if (entry.dash) line["stroke-dasharray"] = entry.dash;
    swatch.appendChild(svgElement("line", line));
    item.appendChild(swatch);
    item.appendChild(document.createTextNode(` ${entry.label}`));
    return item;
  }));
}
