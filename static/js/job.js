// "/jobs/{id}": a job's live state and progress from its event stream (a C* curve that
// grows), cancel; when it is done, its result on its problem: the 2-D profile with the cuts
// as beams, or 3-D heatmaps of objective, planned surface and error; the error histogram,
// the metrics, the sortable cut list and downloads; what the job delivers elsewhere (its
// webhook, its DICOMweb stores) and how far each delivery got.

import { api, raw, events, ApiError } from "./api.js";
import * as plots from "./plots.js";
import { h, fill, num, saveBlob, gridOf } from "./util.js";

const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);

export function jobPage(root, id) {
  const ctl = new AbortController();
  let disposed = false;
  let job = null;
  const curve = { t: [], c: [] }; // best C* against elapsed time, from the stream
  let redraw = null;

  const title = h("h1", {}, "Job ", h("code", {}, id));
  const meta = h("p.meta");
  const state = h("span.state", { testid: "job-state", role: "status" }, "loading");
  const progress = h("dl.progress", { testid: "job-progress", "aria-live": "off" });
  const cancel = h("button.danger", { type: "button", testid: "cancel-job", hidden: true }, "Cancel job");
  const note = h("p.err", { role: "alert" });
  const curveEl = h("div.plot", { testid: "plot-progress", hidden: true, role: "img", "aria-label": "Best cost C* during the run" });
  const result = h("section.result", { "aria-label": "Result" });
  const deliveriesEl = h("section.deliveries", { testid: "deliveries", hidden: true, "aria-label": "Deliveries" });
  let watchingDeliveries = false;
  fill(root, title, meta, h("div.statusbar", {}, h("span", {}, "State: ", state), cancel), progress, note, curveEl, deliveriesEl, result);

  cancel.addEventListener("click", async () => {
    cancel.disabled = true;
    try {
      update(await api(`/v1/jobs/${encodeURIComponent(id)}`, { method: "DELETE" }));
    } catch (e) {
      note.textContent = `Cancel failed: ${e.message}`;
      cancel.disabled = false;
    }
  });

  function update(j) {
    if (disposed) return;
    job = j;
    state.textContent = j.state + (j.cancel_requested && !TERMINAL.has(j.state) ? " (cancelling)" : "");
    state.dataset.state = j.state;
    meta.textContent = `${j.scenario ? "scenario " + j.scenario : "problem given inline"} · ${j.planner || "default planner"} · submitted ${new Date(j.created_at).toLocaleString()}`;
    const p = j.progress;
    fill(progress,
      h("dt", {}, "Round"), h("dd", {}, p.round),
      h("dt", {}, "Nodes expanded"), h("dd", {}, p.nodes_expanded.toLocaleString("en")),
      h("dt", {}, "Best C*"), h("dd", {}, num(p.best_cost)),
      h("dt", {}, "Cuts"), h("dd", {}, p.cuts),
      h("dt", {}, "Elapsed"), h("dd", {}, `${num(p.elapsed_s, 3)} s`));
    cancel.hidden = TERMINAL.has(j.state);
    if (j.error) note.textContent = j.error;
    if (Array.isArray(j.deliveries)) showDeliveries(j.deliveries);
    if (p.best_cost !== null && (curve.t.length === 0 || p.elapsed_s !== curve.t[curve.t.length - 1])) {
      curve.t.push(p.elapsed_s);
      curve.c.push(p.best_cost);
      scheduleCurve();
    }
  }

  // The curve is redrawn at most four times a second, however fast events come.
  function scheduleCurve() {
    if (redraw) return;
    redraw = setTimeout(() => {
      redraw = null;
      // One point is no curve (a job opened after it finished): show it from two on.
      if (disposed || curve.t.length < 2) return;
      curveEl.hidden = false;
      plots.lines(curveEl, [{ name: "best C*", x: curve.t, y: curve.c, color: plots.COLORS.objective, mode: "lines+markers" }],
        { title: { text: "Best cost C* so far" }, xaxis: { title: { text: "elapsed (s)" } }, yaxis: { title: { text: "C*" } }, showlegend: false, height: 260 })
        .catch(failed);
    }, 250);
  }

  function failed(e) {
    if (!disposed) note.textContent = e.message;
  }

  // Deliveries are listed once the job owes some; while any is pending the job is re-read
  // every two seconds (the outbox retries on its own schedule).
  function showDeliveries(ds) {
    deliveriesEl.hidden = ds.length === 0;
    if (ds.length === 0) return;
    fill(deliveriesEl, h("h2", {}, "Deliveries"), h("table.kv", { testid: "deliveries-table" },
      h("thead", {}, h("tr", {}, ["Target", "State", "Attempts", "Next attempt", "Last error"].map((t) => h("th", { scope: "col" }, t)))),
      h("tbody", {}, ds.map((d) => h("tr", { testid: "delivery" },
        h("td", {}, d.target + (d.format ? ` (${d.format})` : "")),
        h("td", { "data-state": d.state }, d.state + (d.delivered_at ? ` ${new Date(d.delivered_at).toLocaleString()}` : "")),
        h("td", {}, d.attempts),
        h("td", {}, d.next_attempt_at ? new Date(d.next_attempt_at).toLocaleString() : "–"),
        h("td", {}, d.last_error || "–"))))));
    if (!watchingDeliveries && ds.some((d) => d.state === "pending")) watchDeliveries();
  }

  async function watchDeliveries() {
    watchingDeliveries = true;
    while (!disposed) {
      await new Promise((r) => setTimeout(r, 2000));
      if (disposed) break;
      let j;
      try { j = await api(`/v1/jobs/${encodeURIComponent(id)}`); } catch (_) { continue; }
      if (Array.isArray(j.deliveries)) showDeliveries(j.deliveries);
      if (!(j.deliveries || []).some((d) => d.state === "pending")) break;
    }
    watchingDeliveries = false;
  }

  async function follow() {
    try {
      update(await api(`/v1/jobs/${encodeURIComponent(id)}`));
    } catch (e) {
      if (e instanceof ApiError && e.status === 404) { state.textContent = "not found"; note.textContent = `No job ${id}.`; return; }
      return failed(e);
    }
    if (!TERMINAL.has(job.state)) {
      try {
        await events(`/v1/jobs/${encodeURIComponent(id)}/events`, (ev) => {
          if (ev.event === "state" || ev.event === "progress") update(JSON.parse(ev.data));
        }, ctl.signal);
      } catch (e) {
        if (disposed) return;
        // The stream broke (a proxy, a restart): poll until the job ends.
        while (!disposed && !TERMINAL.has(job.state)) {
          await new Promise((r) => setTimeout(r, 1000));
          try { update(await api(`/v1/jobs/${encodeURIComponent(id)}`)); } catch (_) { /* keep polling */ }
        }
      }
      if (disposed) return;
      if (!TERMINAL.has(job.state)) update(await api(`/v1/jobs/${encodeURIComponent(id)}`));
    }
    if (job.state === "succeeded") await showResult();
    else if (job.state === "cancelled" && !job.error) note.textContent = "Cancelled.";
  }

  async function showResult() {
    fill(result, h("p.hint", {}, "Loading the result…"));
    const [res, req] = await Promise.all([
      api(`/v1/jobs/${encodeURIComponent(id)}/result`),
      api(`/v1/jobs/${encodeURIComponent(id)}/request`),
    ]);
    const problem = req.problem || await api(`/v1/scenarios/${encodeURIComponent(req.scenario)}`);
    if (disposed) return;
    const g = gridOf(problem);
    const downloads = h("p.buttons", {},
      h("button", { type: "button", testid: "download-result", onclick: () => download(`/v1/jobs/${id}/result`, `${id}.json`) }, "Download result JSON"),
      problem.frame ? h("button", { type: "button", testid: "download-nifti", onclick: () => download(`/v1/jobs/${id}/export.nii.gz`, `${id}.nii.gz`) }, "Download NIfTI export") : null,
      // The DICOM exports need the source an import writes into the problem.
      problem.frame && problem.source ? h("button", { type: "button", testid: "download-rtstruct", onclick: () => download(`/v1/jobs/${id}/export.rtstruct.dcm`, `${id}.rtstruct.dcm`) }, "Download RTSTRUCT") : null,
      problem.frame && problem.source ? h("button", { type: "button", testid: "download-seg", onclick: () => download(`/v1/jobs/${id}/export.seg.dcm`, `${id}.seg.dcm`) }, "Download SEG") : null);
    const hist = h("div.plot", { testid: "plot-error-histogram", role: "img", "aria-label": "Error histogram" });
    const parts = [h("h2", {}, "Result")];
    let drawing;
    if (g.dims === 2) {
      const prof = h("div.plot", { testid: "plot-profile", role: "img", "aria-label": "Profile: initial, objective, floor and planned surfaces with the cuts as beams" });
      parts.push(prof);
      fill(result, parts, hist, h("div.grid2", {}, h("div", {}, metricsTable(res), downloads, identification(res)), cutsTable(res.cuts, 2)));
      drawing = plots.profile(prof, problem, res);
    } else {
      const els = { objective: h("div.plot"), final: h("div.plot"), error: h("div.plot") };
      const surf = h("div.grid3", { testid: "plot-surface", role: "img", "aria-label": "Heatmaps of the objective, the planned surface and the error" }, els.objective, els.final, els.error);
      const gl = h("div.plot", { testid: "plot-surface-3d", hidden: true });
      const glBtn = h("button", { type: "button", testid: "show-3d" }, "Show as a 3-D surface");
      glBtn.addEventListener("click", () => {
        gl.hidden = false;
        glBtn.disabled = true;
        plots.surface3d(gl, problem, res).catch(failed);
      });
      parts.push(surf, h("p.buttons", {}, glBtn), gl);
      fill(result, parts, hist, h("div.grid2", {}, h("div", {}, metricsTable(res), downloads, identification(res)), cutsTable(res.cuts, 3)));
      drawing = plots.heatmaps(els, problem, res);
    }
    await Promise.all([drawing, plots.histogram(hist, res.metrics.histogram)]);
  }

  async function download(path, name) {
    try {
      const r = await raw(path);
      saveBlob(await r.blob(), name);
    } catch (e) {
      failed(e);
    }
  }

  follow().catch(failed);
  return { dispose() { disposed = true; ctl.abort(); clearTimeout(redraw); } };
}

const METRICS = [
  ["cost", "C* (cost)"], ["rmse", "RMSE (mm)"], ["max_abs_error", "Max |e| (mm)"],
  ["violating_points", "Points below the floor"], ["violation_fraction", "Fraction below the floor"],
  ["remaining_pct", "Target left (%)"], ["overcut_pct", "Overcut (%)"],
  ["within_1mm", "Within 1 mm"], ["within_2mm", "Within 2 mm"],
  ["original_volume", "Original volume (mm³)"], ["remaining_volume", "Remaining volume (mm³)"], ["overcut_volume", "Overcut volume (mm³)"],
  ["chamfer", "Chamfer distance (mm)"],
];

function metricsTable(res) {
  const m = res.metrics, s = res.stats;
  return h("table.kv", { testid: "metrics-table" },
    h("caption", {}, "Metrics"),
    h("tbody", {},
      METRICS.map(([k, label]) => h("tr", {}, h("th", { scope: "row" }, label), h("td", {}, num(m[k])))),
      h("tr", {}, h("th", { scope: "row" }, "Cuts"), h("td", {}, res.cuts.length)),
      h("tr", {}, h("th", { scope: "row" }, "Rounds"), h("td", {}, s.rounds)),
      h("tr", {}, h("th", { scope: "row" }, "Nodes expanded"), h("td", {}, s.nodes_expanded.toLocaleString("en"))),
      h("tr", {}, h("th", { scope: "row" }, "Runtime (s)"), h("td", {}, num(s.runtime_s))),
      h("tr", {}, h("th", { scope: "row" }, "Stopped because"), h("td", {}, s.stop_reason))));
}

function identification(res) {
  const id = res.identification;
  if (!id) return null;
  const box = (b) => (b && b.lo !== undefined ? `[${num(b.lo)}, ${num(b.hi)}]` : "–");
  return h("table.kv", { testid: "estimate" },
    h("caption", {}, "Tissue identified online"),
    h("tbody", {},
      h("tr", {}, h("th", { scope: "row" }, "β (J/mm³)"), h("td", {}, `${num(id.beta)} ± ${num(id.beta_sd)}`), h("td", {}, box(id.bounds && id.bounds.beta))),
      h("tr", {}, h("th", { scope: "row" }, "φ (J/mm²)"), h("td", {}, `${num(id.phi)} ± ${num(id.phi_sd)}`), h("td", {}, box(id.bounds && id.bounds.phi))),
      id.shape ? h("tr", {}, h("th", { scope: "row" }, "Spot w (mm), order"), h("td", {}, `${num(id.shape.w)}, ${num(id.shape.order)}`), h("td", {}, box(id.shape.w_box))) : null,
      modelCheckRow(res.model_check)));
}

/** The model check's row (docs/model.md 5.6): status, statistic against its bound. */
function modelCheckRow(mc) {
  if (!mc) return null;
  return h("tr", { testid: "model-check" }, h("th", { scope: "row" }, "Model check"),
    h("td", {}, `${mc.status}${mc.cause ? ` (${mc.cause})` : ""} since observation ${mc.since_step}`), h("td", {}, `${num(mc.statistic)} / bound ${num(mc.threshold)}`));
}

/** The cut list; a column header's button sorts by it (again: the other way). */
export function cutsTable(cuts, dims) {
  const cols = dims === 2
    ? [["i", "#"], ["x", "x (mm)"], ["theta_x", "θ (rad)"], ["power", "Power (W)"]]
    : [["i", "#"], ["x", "x (mm)"], ["y", "y (mm)"], ["theta_x", "θx (rad)"], ["theta_y", "θy (rad)"], ["power", "Power (W)"]];
  const items = cuts.map((c, i) => Object.assign({ i: i + 1, y: 0, theta_x: 0, theta_y: 0 }, c));
  const body = h("tbody");
  let sort = { key: "i", dir: 1 };
  const ths = cols.map(([k, label]) => {
    const b = h("button.sort", { type: "button" }, label);
    const th = h("th", { scope: "col", "aria-sort": k === "i" ? "ascending" : "none" }, b);
    b.addEventListener("click", () => {
      sort = { key: k, dir: sort.key === k ? -sort.dir : 1 };
      for (const t of ths) t.setAttribute("aria-sort", "none");
      th.setAttribute("aria-sort", sort.dir > 0 ? "ascending" : "descending");
      render();
    });
    return th;
  });
  function render() {
    const sorted = items.slice().sort((a, b) => (a[sort.key] - b[sort.key]) * sort.dir);
    fill(body, sorted.map((c) => h("tr", {}, cols.map(([k]) => h("td", {}, k === "i" ? c.i : num(c[k], 5))))));
  }
  render();
  return h("div.scroll", {}, h("table.cuts", { testid: "cuts-table" }, h("caption", {}, `${cuts.length} cuts, in firing order (sort by any column)`), h("thead", {}, h("tr", {}, ths)), body));
}
