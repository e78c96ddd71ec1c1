// Plots with the vendored Plotly.js (strict bundle: no eval, so it runs under the
// service's Content-Security-Policy). It is loaded on first use: the new-plan page and the
// job list do not pay for its megabytes.

import { flatHeights, gridOf, rows } from "./util.js";

let loading = null;

/** Resolves to window.Plotly, loading /vendor/plotly-strict.min.js once. */
export function plotly() {
  if (window.Plotly) return Promise.resolve(window.Plotly);
  if (!loading) {
    loading = new Promise((resolve, reject) => {
      const s = document.createElement("script");
      s.src = "/vendor/plotly-strict.min.js";
      s.onload = () => resolve(window.Plotly);
      s.onerror = () => { loading = null; reject(new Error("the plotting library did not load")); };
      document.head.append(s);
    });
  }
  return loading;
}

const CONFIG = { displaylogo: false, responsive: true, modeBarButtonsToRemove: ["sendDataToCloud"] };
const FONT = { family: "system-ui, sans-serif", size: 12, color: "#1f2328" };
// Okabe-Ito: distinguishable with the common colour-vision deficiencies.
export const COLORS = { initial: "#6e7781", objective: "#0072b2", constraint: "#d55e00", final: "#009e73", beam: "#e69f00" };

function layout(extra) {
  return Object.assign({ font: FONT, margin: { l: 56, r: 16, t: 36, b: 44 }, paper_bgcolor: "#fff", plot_bgcolor: "#fff" }, extra);
}

async function draw(el, data, lay) {
  const P = await plotly();
  await P.react(el, data, layout(lay), CONFIG);
  el.dataset.drawn = "true";
}

/** Linear interpolation of `f` (on increasing `xs`) at `x`, clamped at the ends. */
function interp1(xs, f, x) {
  const n = xs.length;
  if (x <= xs[0]) return f[0];
  if (x >= xs[n - 1]) return f[n - 1];
  let lo = 0, hi = n - 1;
  while (hi - lo > 1) { const m = (lo + hi) >> 1; if (xs[m] <= x) lo = m; else hi = m; }
  const t = (x - xs[lo]) / (xs[hi] - xs[lo]);
  return f[lo] + t * (f[hi] - f[lo]);
}

/** Bilinear interpolation of flat grid-order heights at (x, y), clamped at the edges. */
function interp2(g, f, x, y) {
  const cl = (a, v) => Math.min(Math.max(v, a[0]), a[a.length - 1]);
  const idx = (a, v) => { let lo = 0, hi = a.length - 1; while (hi - lo > 1) { const m = (lo + hi) >> 1; if (a[m] <= v) lo = m; else hi = m; } return lo; };
  x = cl(g.x, x); y = cl(g.y, y);
  const i = Math.min(idx(g.x, x), g.nx - 2), j = Math.min(idx(g.y, y), g.ny - 2);
  const tx = (x - g.x[i]) / (g.x[i + 1] - g.x[i]), ty = (y - g.y[j]) / (g.y[j + 1] - g.y[j]);
  const at = (a, b) => f[b * g.nx + a];
  return (1 - ty) * ((1 - tx) * at(i, j) + tx * at(i + 1, j)) + ty * ((1 - tx) * at(i, j + 1) + tx * at(i + 1, j + 1));
}

/**
 * What a result means on its problem: per point (grid order) its height, its error
 * e = z - z_d at its own (x, y), and whether it lies below the floor (docs/model.md 4).
 */
export function analyse(problem, points) {
  const g = gridOf(problem);
  const n = g.nx * g.ny;
  const zd = flatHeights(problem.objective, n);
  const zc = flatHeights(problem.constraint, n);
  const at = g.dims === 2 ? (f, p) => interp1(g.x, f, p[0]) : (f, p) => interp2(g, f, p[0], p[1]);
  const z = points.map((p) => p[2]);
  const err = points.map((p) => p[2] - at(zd, p));
  const violating = zc ? points.map((p) => p[2] < at(zc, p) - 1e-9) : points.map(() => false);
  return { g, zd, zc, z, err, violating };
}

/** 2-D: initial, objective, floor and final profiles, the cuts as beams. */
export function profile(el, problem, result) {
  const g = gridOf(problem);
  const zd = flatHeights(problem.objective, g.nx);
  const z0 = flatHeights(problem.initial, g.nx) || g.x.map(() => 0);
  const zc = flatHeights(problem.constraint, g.nx);
  const a = analyse(problem, result.points);
  const data = [
    { x: g.x, y: z0, name: "initial", mode: "lines", line: { color: COLORS.initial, dash: "dot" } },
    { x: g.x, y: zd, name: "objective", mode: "lines", line: { color: COLORS.objective } },
  ];
  if (zc) data.push({ x: g.x, y: zc, name: "floor (constraint)", mode: "lines", line: { color: COLORS.constraint, dash: "dash" } });
  data.push({ x: result.points.map((p) => p[0]), y: a.z, name: "planned surface", mode: "lines", line: { color: COLORS.final, width: 2.5 } });
  const [zb, zt] = zRange([...z0, ...zd, ...a.z, ...(zc || [])]);
  if (result.cuts.length) data.push(beams(result.cuts, zb, zt, { name: `cuts (${result.cuts.length} beams)`, mode: "lines", line: { color: COLORS.beam, width: 1 }, opacity: 0.45, hoverinfo: "skip" }));
  const v = a.violating.map((b, i) => (b ? i : -1)).filter((i) => i >= 0);
  if (v.length) data.push({ x: v.map((i) => result.points[i][0]), y: v.map((i) => a.z[i]), name: `below the floor (${v.length})`, mode: "markers", marker: { color: "#000", symbol: "x", size: 7 } });
  return draw(el, data, {
    title: { text: "Profile: surfaces and cuts" }, height: 420,
    xaxis: { title: { text: "x (mm)" } }, yaxis: { title: { text: "z (mm)" }, range: [zb, zt] },
    legend: { orientation: "h", y: -0.18 },
  });
}

/** The z range a profile shows: its heights, with room above for the beams. */
function zRange(all) {
  const top = Math.max(...all), bottom = Math.min(...all);
  const span = Math.max(top - bottom, 1e-3);
  return [bottom - 0.05 * span, top + 0.15 * span];
}

/**
 * 2-D cuts as one trace of beams from zt down to zb. The beam axis passes through (x_L, 0)
 * with direction (sin θ, -cos θ), so x(z) = x_L - z tan θ.
 */
function beams(cuts, zb, zt, trace) {
  const x = [], y = [];
  for (const c of cuts) {
    const t = Math.tan(c.theta_x || 0);
    x.push(c.x - zt * t, c.x - zb * t, null);
    y.push(zt, zb, null);
  }
  return Object.assign({ x, y }, trace);
}

/** Where the pending cuts aim in 3-D: the first and the rest of the batch, as markers. */
function aims(batch) {
  const out = [];
  if (!batch.length) return out;
  out.push({ type: "scatter", mode: "markers", x: [batch[0].x], y: [batch[0].y || 0], name: "next cut", marker: { symbol: "star", size: 14, color: COLORS.beam, line: { color: "#000", width: 1 } } });
  if (batch.length > 1) out.push({ type: "scatter", mode: "markers", x: batch.slice(1).map((c) => c.x), y: batch.slice(1).map((c) => c.y || 0), name: `rest of the batch (${batch.length - 1})`, marker: { symbol: "circle-open", size: 6, color: "#fff" } });
  return out;
}

/** 3-D: heatmaps of the objective, the planned surface and the error, violations marked. */
export async function heatmaps(els, problem, result) {
  const a = analyse(problem, result.points);
  const { g } = a;
  const zmin = Math.min(...a.zd, ...a.z), zmax = Math.max(...a.zd, ...a.z);
  const depth = (title, flat) => [{ type: "heatmap", x: g.x, y: g.y, z: rows(flat, g.nx, g.ny), colorscale: "Viridis", zmin, zmax, colorbar: { title: { text: "z (mm)" }, thickness: 12 } }];
  const lay = (title) => ({ title: { text: title }, height: 380, xaxis: { title: { text: "x (mm)" }, constrain: "domain" }, yaxis: { title: { text: "y (mm)" }, scaleanchor: "x" } });
  const lim = Math.max(1e-6, ...a.err.map(Math.abs));
  const errData = [{ type: "heatmap", x: g.x, y: g.y, z: rows(a.err, g.nx, g.ny), colorscale: "RdBu", reversescale: true, zmid: 0, zmin: -lim, zmax: lim, colorbar: { title: { text: "e (mm)" }, thickness: 12 }, hovertemplate: "x %{x}<br>y %{y}<br>e %{z:.3f} mm<extra></extra>" }];
  const vi = a.violating.map((b, i) => (b ? i : -1)).filter((i) => i >= 0);
  if (vi.length) errData.push({ type: "scatter", mode: "markers", x: vi.map((i) => result.points[i][0]), y: vi.map((i) => result.points[i][1]), name: "below the floor", marker: { symbol: "x", color: "#000", size: 6 } });
  await Promise.all([
    draw(els.objective, depth("objective", a.zd), lay("Objective z_d")),
    draw(els.final, depth("final", a.z), lay("Planned surface")),
    draw(els.error, errData, Object.assign(lay(`Error e = z − z_d (${vi.length} below the floor)`), { showlegend: false })),
  ]);
}

/** 3-D surface of the planned result over the objective (WebGL; drawn on request). */
export function surface3d(el, problem, result) {
  const a = analyse(problem, result.points);
  const { g } = a;
  return draw(el, [
    { type: "surface", x: g.x, y: g.y, z: rows(a.z, g.nx, g.ny), name: "planned", colorscale: "Viridis", showscale: false },
    { type: "surface", x: g.x, y: g.y, z: rows(a.zd, g.nx, g.ny), name: "objective", opacity: 0.35, colorscale: [[0, "#0072b2"], [1, "#0072b2"]], showscale: false },
  ], { title: { text: "Planned surface (solid) over the objective (translucent)" }, height: 520, scene: { xaxis: { title: { text: "x (mm)" } }, yaxis: { title: { text: "y (mm)" } }, zaxis: { title: { text: "z (mm)" } }, aspectmode: "data" } });
}

/** The error histogram of the metrics. */
export function histogram(el, hist) {
  const centers = hist.counts.map((_, i) => (hist.edges[i] + hist.edges[i + 1]) / 2);
  const widths = hist.counts.map((_, i) => hist.edges[i + 1] - hist.edges[i]);
  return draw(el, [{ type: "bar", x: centers, y: hist.counts, width: widths, marker: { color: centers.map((c) => (c < 0 ? COLORS.constraint : COLORS.objective)) }, hovertemplate: "e %{x:.2f} mm: %{y} points<extra></extra>" }],
    { title: { text: "Error histogram (e < 0 overcut, e > 0 left)" }, height: 300, bargap: 0.02, xaxis: { title: { text: "e (mm)" } }, yaxis: { title: { text: "points" } } });
}

/** A line plot of named series {name, x, y, color?, dash?}. */
export function lines(el, series, lay) {
  // Copies: Plotly.react redraws only data whose arrays are new objects, and callers grow
  // theirs in place.
  const data = series.map((s) => ({ x: s.x.slice(), y: s.y.slice(), name: s.name, mode: s.mode || "lines+markers", line: { color: s.color, dash: s.dash }, marker: { size: 5 } }));
  return draw(el, data, Object.assign({ height: 300, legend: { orientation: "h", y: -0.3 } }, lay));
}

/**
 * Session surfaces: the objective (and floor) with the observed surfaces so far, latest
 * solid, and the cuts pending before the next observation as beams (the next one bold, the
 * rest of its batch thin and dashed).
 */
export function sessionProfile(el, problem, steps, initial, batch = []) {
  const data = [];
  if (problem) {
    const g = gridOf(problem);
    data.push({ x: g.x, y: flatHeights(problem.objective, g.nx), name: "objective", mode: "lines", line: { color: COLORS.objective } });
    const zc = flatHeights(problem.constraint, g.nx);
    if (zc) data.push({ x: g.x, y: zc, name: "floor", mode: "lines", line: { color: COLORS.constraint, dash: "dash" } });
    if (initial) data.push({ x: g.x, y: initial, name: "initial", mode: "lines", line: { color: COLORS.initial, dash: "dot" } });
  }
  steps.forEach((s, i) => {
    const last = i === steps.length - 1;
    data.push({ x: s.observed.map((p) => p[0]), y: s.observed.map((p) => p[2]), name: last ? `observed after cut ${s.step}` : `cut ${s.step}`, mode: "lines", showlegend: last, line: { color: last ? COLORS.final : "#9bd4c0", width: last ? 2.5 : 1 } });
  });
  const yaxis = { title: { text: "z (mm)" } };
  if (batch.length) {
    const [zb, zt] = zRange(data.flatMap((t) => t.y));
    yaxis.range = [zb, zt];
    if (batch.length > 1) data.push(beams(batch.slice(1), zb, zt, { name: `rest of the batch (${batch.length - 1})`, mode: "lines", line: { color: COLORS.beam, width: 1, dash: "dot" }, opacity: 0.6, hoverinfo: "skip" }));
    data.push(beams(batch.slice(0, 1), zb, zt, { name: "next cut", mode: "lines", line: { color: COLORS.beam, width: 3 } }));
  }
  return draw(el, data, { title: { text: "Surface as it changes" }, height: 380, xaxis: { title: { text: "x (mm)" } }, yaxis, legend: { orientation: "h", y: -0.2 } });
}

/**
 * Session surface in 3-D problems: the latest observed heights (the initial surface before
 * the first step) as a heatmap, where the pending cuts aim marked on it.
 */
export function sessionHeatmap(el, problem, step, batch = []) {
  const g = gridOf(problem);
  const z = step ? step.observed.map((p) => p[2]) : flatHeights(problem.initial, g.nx * g.ny) || new Array(g.nx * g.ny).fill(0);
  return draw(el, [{ type: "heatmap", x: g.x, y: g.y, z: rows(z, g.nx, g.ny), colorscale: "Viridis", colorbar: { title: { text: "z (mm)" }, thickness: 12 } }, ...aims(batch)],
    { title: { text: step ? `Observed surface after cut ${step.step}` : "Initial surface" }, height: 380, xaxis: { title: { text: "x (mm)" } }, yaxis: { title: { text: "y (mm)" }, scaleanchor: "x" }, legend: { orientation: "h", y: -0.2 } });
}
