// "/sessions/{id}": a feedback session. Advance on the simulated plant (one cut, or the
// whole pending batch where the session observes every n cuts) or post an observation file;
// see the surface change with the pending cuts drawn on it, the C* history and the tissue
// estimate with its credible box per step. Steps come from the summary's `history` when it has one, else from
// the paged /v1/sessions/{id}/steps.

import { api, ApiError } from "./api.js";
import * as plots from "./plots.js";
import { h, fill, num, flatHeights, gridOf } from "./util.js";

export function sessionPage(root, id) {
  let disposed = false;
  let session = null;
  let steps = [];
  let problem = null;
  // The estimate the last step answer carried (the box the pending cuts were planned for).
  let answered = null;
  const base = `/v1/sessions/${encodeURIComponent(id)}`;

  const count = h("span", { testid: "session-step-count", role: "status" }, "…");
  const observations = h("span", { testid: "session-observation-count" }, "…");
  const stateEl = h("span.state");
  const meta = h("p.meta");
  const advance = h("button.primary", { type: "button", testid: "session-advance", disabled: true }, "Advance one cut");
  const obsFile = h("input", { type: "file", id: "obs-file", accept: ".json,application/json", testid: "observation-file" });
  const obsBtn = h("button", { type: "button", testid: "post-observation" }, "Post observation");
  const note = h("p.err", { role: "alert" });
  const surface = h("div.plot", { testid: "plot-session-surface", role: "img", "aria-label": "The surface after each executed cut" });
  const cost = h("div.plot", { testid: "plot-cost-history", role: "img", "aria-label": "C* of the observed surface and the re-plan's prediction per step" });
  const estPlot = h("div.plot", { testid: "plot-estimate", hidden: true, role: "img", "aria-label": "Tissue estimate with its credible box per step" });
  const estimate = h("div", { testid: "estimate" });
  const next = h("p.meta", { testid: "session-next" });
  fill(root,
    h("h1", {}, "Session ", h("code", {}, id)), meta,
    h("div.statusbar", {}, h("span", {}, "State: ", stateEl), h("span", {}, "Cuts executed: ", count), h("span", {}, "Observations: ", observations), advance),
    h("div.row", {}, h("div.field", {}, h("label", { for: "obs-file" }, "Observed surface (JSON: heights or points)"), obsFile), h("div.field.end", {}, obsBtn)),
    note, next, h("div.grid2", {}, surface, cost), h("h2", {}, "Tissue estimate"), estPlot, estimate);

  async function loadSteps(s) {
    if (Array.isArray(s.history)) return s.history;
    // The service's `next` is the URL of the following page (null on the last one).
    const out = [];
    let url = `${base}/steps?limit=100&after=0`;
    for (let guard = 0; url && guard < 10000; guard++) {
      const page = await api(url);
      out.push(...page.items);
      url = page.items.length ? page.next : null;
    }
    return out;
  }

  async function refresh() {
    session = await api(base);
    steps = await loadSteps(session);
    if (!problem && session.scenario) problem = await api(`/v1/scenarios/${encodeURIComponent(session.scenario)}`);
    render();
  }

  function render() {
    if (disposed) return;
    const s = session;
    const done = s.done || s.state === "done";
    count.textContent = String(s.cuts_done);
    observations.textContent = String(s.observations !== undefined ? s.observations : steps.length);
    const batch = pending(s);
    stateEl.textContent = done ? `done (${s.reason})` : "active";
    meta.textContent = `${s.scenario ? "scenario " + s.scenario : "problem given inline"} · ${s.planner} · seed ${s.seed} · ${s.plant ? "simulated plant" : "a robot posts observations"}`;
    advance.textContent = batch.length > 1 ? `Advance ${batch.length} cuts` : "Advance one cut";
    advance.disabled = done || !s.plant;
    advance.title = s.plant ? "" : "no simulated plant: post observations instead";
    obsBtn.disabled = done;
    const cut = (c) => `x ${num(c.x)}${c.y ? ", y " + num(c.y) : ""} mm, θ ${num(c.theta_x || 0)} rad, ${num(c.power)} W`;
    const est = plannedFor();
    const box = est && est.box ? `; planned for β in ${range(est.box.beta)}, φ in ${range(est.box.phi)}` : "";
    next.textContent = !batch.length ? (done ? "No next cut: the session is done." : "")
      : `${batch.length > 1 ? `Next batch: ${batch.length} cuts before the next observation, the first` : "Next cut"}: ${cut(batch[0])}; predicted C* ${num(s.predicted_cost)}${box}`;
    draw();
    renderEstimate();
  }

  /** The cuts to execute before the next observation (`next_cut` first); none once done. */
  function pending(s) {
    if (Array.isArray(s.next_cuts) && s.next_cuts.length) return s.next_cuts;
    return s.next_cut ? [s.next_cut] : [];
  }

  /**
   * The estimate and box the pending cuts were planned with: the session's current one, else
   * the last step answer's, else the last recorded step's.
   */
  function plannedFor() {
    const last = steps.length ? steps[steps.length - 1] : session.last_step;
    return session.identification || answered || (last && last.estimate) || null;
  }

  const range = (b) => (Array.isArray(b) ? `[${num(b[0])}, ${num(b[1])}]` : "–");

  function draw() {
    const dims = problem ? gridOf(problem).dims : (steps.length && steps[0].observed.some((p) => p[1] !== 0) ? 3 : 2);
    const batch = pending(session);
    if (dims === 2) {
      const initial = problem ? (flatHeights(problem.initial, gridOf(problem).nx) || problem.grid.x.map(() => 0)) : null;
      plots.sessionProfile(surface, problem, steps.slice(-8), initial, batch).catch(failed);
    } else if (problem) {
      plots.sessionHeatmap(surface, problem, steps.length ? steps[steps.length - 1] : null, batch).catch(failed);
    } else {
      fill(surface, h("p.hint", {}, steps.length ? "3-D session on an inline problem: no grid to draw on." : "No cut executed yet."));
    }
    const xs = [0, ...steps.map((s) => s.step)];
    const measured = [session.initial_metrics.cost, ...steps.map((s) => s.metrics.cost)];
    const series = [{ name: "C* of the observed surface", x: xs, y: measured, color: plots.COLORS.final }];
    if (steps.length) series.push({ name: "C* the re-plan predicts", x: steps.map((s) => s.step), y: steps.map((s) => s.predicted_cost), color: plots.COLORS.objective, dash: "dash" });
    plots.lines(cost, series, { title: { text: "C* history" }, xaxis: { title: { text: "cuts executed" }, dtick: steps.length < 12 ? 1 : undefined }, yaxis: { title: { text: "C*" } }, height: 380 }).catch(failed);
  }

  function renderEstimate() {
    const withEst = steps.filter((s) => s.estimate);
    // The session's own estimate; a step answer's where the summary does not carry one.
    const current = session.identification || answered;
    if (!withEst.length && !current) {
      fill(estimate, h("p", {}, "identification off"));
      estPlot.hidden = true;
      return;
    }
    const box = range;
    fill(estimate,
      current ? h("p", {}, `Current: β ${num(current.beta)} ± ${num(current.beta_sd)} J/mm³, box ${box(current.box && current.box.beta)}; φ ${num(current.phi)} ± ${num(current.phi_sd)} J/mm², box ${box(current.box && current.box.phi)}`) : null,
      current && current.model_check ? h("p", { testid: "model-check" }, `Model check: ${current.model_check.status}${current.model_check.cause ? ` (${current.model_check.cause})` : ""} since observation ${current.model_check.since_step} (statistic ${num(current.model_check.statistic)}, bound ${num(current.model_check.threshold)})`) : null,
      h("div.scroll", {}, h("table.list", {},
        h("caption", {}, "Estimate after each step"),
        h("thead", {}, h("tr", {}, ["Step", "β (J/mm³)", "β box", "φ (J/mm²)", "φ box"].map((c) => h("th", { scope: "col" }, c)))),
        h("tbody", {}, steps.map((s) => s.estimate
          ? h("tr", {}, h("td", {}, s.step), h("td", {}, `${num(s.estimate.beta)} ± ${num(s.estimate.beta_sd)}`), h("td", {}, box(s.estimate.box && s.estimate.box.beta)), h("td", {}, `${num(s.estimate.phi)} ± ${num(s.estimate.phi_sd)}`), h("td", {}, box(s.estimate.box && s.estimate.box.phi)))
          : h("tr", {}, h("td", {}, s.step), h("td", { colspan: 4 }, "identification off")))))));
    if (withEst.length) {
      estPlot.hidden = false;
      const bar = (k) => ({
        type: "scatter", mode: "lines+markers", name: k === "beta" ? "β" : "φ", yaxis: k === "beta" ? "y" : "y2",
        x: withEst.map((s) => s.step), y: withEst.map((s) => s.estimate[k]),
        error_y: { type: "data", symmetric: false, array: withEst.map((s) => (s.estimate.box ? s.estimate.box[k][1] - s.estimate[k] : 0)), arrayminus: withEst.map((s) => (s.estimate.box ? s.estimate[k] - s.estimate.box[k][0] : 0)) },
      });
      plots.plotly().then((P) => P.react(estPlot, [bar("beta"), bar("phi")], { height: 300, title: { text: "Estimate and credible box per step" }, xaxis: { title: { text: "cuts executed" } }, yaxis: { title: { text: "β (J/mm³)" } }, yaxis2: { title: { text: "φ (J/mm²)" }, overlaying: "y", side: "right" }, legend: { orientation: "h", y: -0.3 } }, { displaylogo: false, responsive: true })).catch(failed);
    }
  }

  function failed(e) {
    if (!disposed) note.textContent = e.message;
  }

  async function act(fn, btn) {
    btn.disabled = true;
    note.textContent = "";
    try {
      const answer = await fn();
      answered = (answer && answer.estimate) || null;
      await refresh();
    } catch (e) {
      failed(e);
      if (session) render();
    }
  }

  advance.addEventListener("click", () => act(() => api(`${base}/advance`, { method: "POST" }), advance));
  obsBtn.addEventListener("click", () => act(async () => {
    const f = obsFile.files[0];
    if (!f) throw new Error("choose an observation file first");
    let body;
    try { body = JSON.parse(await f.text()); } catch (e) { throw new Error(`${f.name} is not JSON: ${e.message}`); }
    return api(`${base}/observations`, { method: "POST", json: body });
  }, obsBtn));

  refresh().catch((e) => {
    if (e instanceof ApiError && e.status === 404) { count.textContent = "0"; stateEl.textContent = "not found"; }
    failed(e);
  });
  return { dispose() { disposed = true; } };
}
