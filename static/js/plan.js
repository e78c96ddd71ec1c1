// "/": a new plan. The problem is a scenario, a problem JSON file, or an imaging file (NIfTI
// label map or RTSTRUCT: its labels are listed by /v1/imports/inspect, the user picks
// target and avoid, /v1/imports makes the problem); then planner, control and seed; submit
// goes to /jobs/{id}. The same form starts a feedback session on a simulated plant.

import { api, ApiError } from "./api.js";
import { go } from "./nav.js";
import { h, fill, field, num } from "./util.js";

// The planner's fields: [key, label, kind, the default's place in GET /v1/defaults'
// `planner` (shared) or its kind's object (own), or a fixed hint].
const GRAPH = [
  ["k_f", "k_f: tree size per round", "integer", "own"],
  ["max_rounds", "Max rounds", "integer", "shared"],
  ["max_cuts", "Max cuts", "integer", "shared"],
  ["lambda", "λ: overcut weight", "number", "shared"],
  ["theta_max", "Max tilt θ (rad)", "number", "laser max_angle"],
  ["debulk", "Debulk first", ["", "none", "nonlinear-opt"], "planner default"],
];
const NONLINEAR = [
  ["max_rounds", "Max rounds", "integer", "shared"],
  ["max_cuts", "Max cuts", "integer", "shared"],
  ["lambda", "λ: overcut weight", "number", "shared"],
  ["starts", "Starts", "integer", "own"],
  ["max_iter", "Max iterations", "integer", "own"],
];

// The service's defaults (GET /v1/defaults), once they have arrived: the form shows them
// as placeholders and copies none of them.
let defaults = null;

/** The placeholder of planner field `key` of `kind`: its default, once known. */
function plannerHint(kind, key, where) {
  if (where !== "shared" && where !== "own") return where;
  const v = defaults && (where === "shared" ? defaults.planner[key] : defaults.planner[kind]?.[key]);
  if (v === undefined || v === null) return "planner default";
  const most = key === "starts" ? defaults.planner[kind]?.max_starts : undefined;
  return most === undefined ? `default ${v}` : `default ${v}, 1 to ${most}`;
}

function numberInput(path, kind, placeholder) {
  return h("input", { type: "number", step: kind === "integer" ? "1" : "any", min: "0", placeholder, "data-path": path, inputmode: kind === "integer" ? "numeric" : "decimal" });
}

/** The value of a number input (a select's text), or undefined when empty. */
function val(input) {
  const s = input.value.trim();
  if (s === "") return undefined;
  if (input.tagName === "SELECT") return s;
  const n = Number(s);
  return Number.isFinite(n) ? n : s; // a non-number goes to the service, which names the field
}

export function planPage(root) {
  let problemFromFile = null; // {problem, label}
  let imported = null; // answer of /v1/imports
  let disposed = false;

  const errors = h("div.errors", { role: "alert", testid: "form-errors" });
  const scenarioSel = h("select", { testid: "scenario-select", "data-path": "scenario" });
  const scenarioInfo = h("p.hint", { "aria-live": "polite" });
  const sources = ["scenario", "json", "image"];
  const radios = {};
  const srcLabels = { scenario: "Scenario", json: "Problem JSON file", image: "Imaging (NIfTI or RTSTRUCT)" };
  const srcGroup = h("div.radios", { role: "radiogroup", "aria-label": "Problem source" }, sources.map((s) => {
    radios[s] = h("input", { type: "radio", name: "source", value: s, id: "src-" + s, checked: s === "scenario" });
    return h("span.radio", {}, radios[s], h("label", { for: "src-" + s }, srcLabels[s]));
  }));

  const jsonFile = h("input", { type: "file", accept: ".json,application/json", testid: "problem-file" });
  const jsonInfo = h("p.hint", { "aria-live": "polite" });

  const imageFile = h("input", { type: "file", accept: ".nii,.gz,.dcm,application/dicom,application/gzip", testid: "image-file" });
  const labelsBox = h("div.labels", { testid: "image-labels" });
  const floorMargin = h("input", { type: "number", step: "any", min: "0", "data-path": "options.floor_margin" });
  const avoidMargin = h("input", { type: "number", step: "any", min: "0", "data-path": "options.avoid_margin" });
  const importBtn = h("button", { type: "button", testid: "import-image", disabled: true }, "Import");
  const importReport = h("div.report", { testid: "import-report", "aria-live": "polite" });

  const panes = {
    scenario: h("div.pane", {}, field("Scenario", scenarioSel), scenarioInfo),
    json: h("div.pane", { hidden: true }, field("Problem JSON", jsonFile, "A problem as `ablation-planner scenario NAME` prints it."), jsonInfo),
    image: h("div.pane", { hidden: true },
      field("Image file", imageFile, ".nii, .nii.gz or an RTSTRUCT .dcm; its labels are listed once it is read."),
      labelsBox,
      h("div.row", {}, field("Floor margin (mm)", floorMargin), field("Avoid margin (mm)", avoidMargin), h("div.field.end", {}, importBtn)),
      importReport),
  };

  const kindSel = h("select", { "data-path": "planner.kind" }, h("option", { value: "graph-search" }, "graph-search"), h("option", { value: "nonlinear-opt" }, "nonlinear-opt"));
  const params = h("div.row");
  let paramInputs = {};
  function renderParams() {
    const spec = kindSel.value === "graph-search" ? GRAPH : NONLINEAR;
    const keep = {};
    for (const [k, inp] of Object.entries(paramInputs)) keep[k] = inp.value;
    paramInputs = {};
    fill(params, spec.map(([k, label, kind, where]) => {
      const ph = plannerHint(kindSel.value, k, where);
      const inp = Array.isArray(kind)
        ? h("select", { "data-path": "planner." + k }, kind.map((o) => h("option", { value: o }, o || ph)))
        : numberInput("planner." + k, kind, ph);
      inp.id = "p-" + k;
      if (keep[k] !== undefined) inp.value = keep[k];
      paramInputs[k] = inp;
      return field(label, inp);
    }));
  }
  kindSel.addEventListener("change", renderParams);
  renderParams();

  const modeSel = h("select", { "data-path": "control.mode" }, h("option", { value: "feedforward" }, "feed-forward (plan once)"), h("option", { value: "feedback" }, "feedback (re-plan after every cut)"));
  const plant = {
    beta: numberInput("control.plant.beta", "number", "problem's β"),
    phi: numberInput("control.plant.phi", "number", "problem's φ"),
    noise_std: numberInput("control.plant.noise_std", "number", ""),
    w: numberInput("control.plant.w", "number", "laser's w"),
    order: numberInput("control.plant.order", "number", "laser's order"),
    pulse_jitter: numberInput("control.plant.pulse_jitter", "number", "0"),
    outlier_rate: numberInput("control.plant.outlier_rate", "number", "0"),
    outlier_mm: numberInput("control.plant.outlier_mm", "number", "0"),
    dropout: numberInput("control.plant.dropout", "number", "0"),
  };
  const identify = h("input", { type: "checkbox", id: "identify", "data-path": "control.identify" });
  const seed = h("input", { type: "number", min: "0", step: "1", "data-path": "seed", inputmode: "numeric" });
  const submit = h("button.primary", { type: "submit", testid: "submit-plan" }, "Plan");
  const startSession = h("button", { type: "button", testid: "start-session" }, "Start feedback session");

  const form = h("form.plan", { novalidate: true },
    h("fieldset", {}, h("legend", {}, "Problem"), srcGroup, panes.scenario, panes.json, panes.image),
    h("fieldset", {}, h("legend", {}, "Planner"), h("div.row", {}, field("Planner", kindSel)), params),
    h("fieldset", {}, h("legend", {}, "Control and plant"),
      h("div.row", {}, field("Mode", modeSel),
        field("Plant β (J/mm³)", plant.beta), field("Plant φ (J/mm²)", plant.phi), field("Sensor noise σ (mm)", plant.noise_std),
        field("Plant beam w (mm)", plant.w), field("Plant beam order P", plant.order),
        field("Pulse jitter", plant.pulse_jitter), field("Outlier rate", plant.outlier_rate),
        field("Outlier size (mm)", plant.outlier_mm), field("Dropout", plant.dropout),
        h("div.field.check", {}, identify, h("label", { for: "identify" }, "Identify β and φ online (feedback)"))),
      h("p.hint", {}, "The plant is the simulated tissue the cuts act on (feedback and sessions); empty fields take the problem's tissue and laser. With outliers or dropouts its sensor measures heights on the grid; patches of other tissue go in the JSON (control.plant.patches).")),
    h("div.row", {}, field("Seed", seed), h("div.field.end", {}, h("span.buttons", {}, submit, startSession))),
    errors);

  fill(root, h("h1", {}, "New plan"), form);

  const source = () => sources.find((s) => radios[s].checked);
  for (const s of sources) {
    radios[s].addEventListener("change", () => {
      for (const t of sources) panes[t].hidden = t !== source();
    });
  }

  // Left empty, a field takes the service's default: the placeholders say which.
  api("/v1/defaults").then((d) => {
    if (disposed) return;
    defaults = d;
    renderParams();
    floorMargin.placeholder = String(d.imports.floor_margin);
    avoidMargin.placeholder = String(d.imports.avoid_margin);
    plant.noise_std.placeholder = String(d.control.plant.noise_std);
    seed.placeholder = String(d.seed);
  }).catch((e) => showError(e));

  let scenarios = [];
  api("/v1/scenarios").then((r) => {
    if (disposed) return;
    scenarios = r.scenarios;
    fill(scenarioSel, scenarios.map((s) => h("option", { value: s.name }, `${s.name} (${s.dims}-D, ${s.points} points)`)));
    describe();
  }).catch((e) => showError(e));
  function describe() {
    const s = scenarios.find((x) => x.name === scenarioSel.value);
    scenarioInfo.textContent = s ? s.description : "";
  }
  scenarioSel.addEventListener("change", describe);

  jsonFile.addEventListener("change", async () => {
    problemFromFile = null;
    jsonInfo.textContent = "";
    const f = jsonFile.files[0];
    if (!f) return;
    try {
      const v = JSON.parse(await f.text());
      const p = v.problem && v.problem.grid ? v.problem : v;
      if (!p.grid || !Array.isArray(p.grid.x)) throw new Error("no grid.x: not a problem");
      problemFromFile = { problem: p, label: f.name };
      jsonInfo.textContent = `${f.name}: ${p.grid.y ? "3-D" : "2-D"}, ${p.grid.x.length * (p.grid.y ? p.grid.y.length : 1)} grid points.`;
    } catch (e) {
      jsonInfo.textContent = `${f.name} is not a problem JSON: ${e.message}`;
    }
  });

  imageFile.addEventListener("change", async () => {
    imported = null;
    fill(importReport);
    fill(labelsBox, h("p.hint", {}, "Reading the file…"));
    importBtn.disabled = true;
    const f = imageFile.files[0];
    if (!f) { fill(labelsBox); return; }
    const fd = new FormData();
    fd.append("file", f, f.name);
    try {
      const r = await api("/v1/imports/inspect", { method: "POST", body: fd });
      renderLabels(r);
    } catch (e) {
      fill(labelsBox, h("p.err", {}, `${f.name}: ${e.message}`));
    }
  });

  // Each label (NIfTI integer) or ROI (RTSTRUCT, by number) is a row with two checkboxes.
  function renderLabels(ins) {
    const items = ins.format === "nifti"
      ? ins.labels.map((l) => ({ ref: l.label, text: `label ${l.label}`, detail: `${l.voxels} voxels`, usable: true }))
      : ins.rois.map((r) => ({ ref: r.number, text: `${r.number} ${r.name}`, detail: `${r.closed_contours} closed contours` + (r.ignored_contours ? `, ${r.ignored_contours} ignored` : ""), usable: r.closed_contours > 0 }));
    if (!items.length) { fill(labelsBox, h("p.err", {}, "The file holds no label to plan on.")); return; }
    const table = h("table.labels", { testid: "label-table" },
      h("caption", {}, ins.format === "nifti" ? `NIfTI label map ${ins.dims.join(" × ")} voxels: pick the target and what to avoid` : "RT Structure Set: pick the target ROIs and what to avoid"),
      h("thead", {}, h("tr", {}, h("th", { scope: "col" }, ins.format === "nifti" ? "Label" : "ROI"), h("th", { scope: "col" }, "Size"), h("th", { scope: "col" }, "Target"), h("th", { scope: "col" }, "Avoid"))),
      h("tbody", {}, items.map((it, i) => {
        const t = h("input", { type: "checkbox", id: `tgt-${i}`, "data-role": "target", "data-ref": it.ref, disabled: !it.usable, checked: i === 0 && it.usable, "aria-label": `${it.text} is target` });
        const a = h("input", { type: "checkbox", id: `avd-${i}`, "data-role": "avoid", "data-ref": it.ref, disabled: !it.usable, "aria-label": `avoid ${it.text}` });
        // A region is target or avoid, not both.
        t.addEventListener("change", () => { if (t.checked) a.checked = false; });
        a.addEventListener("change", () => { if (a.checked) t.checked = false; });
        return h("tr", {}, h("th", { scope: "row" }, it.text), h("td", {}, it.detail), h("td", {}, t), h("td", {}, a));
      })));
    fill(labelsBox, table);
    importBtn.disabled = false;
  }

  function picked(role) {
    return [...labelsBox.querySelectorAll(`input[data-role=${role}]:checked`)].map((c) => Number(c.dataset.ref));
  }

  importBtn.addEventListener("click", async () => {
    const f = imageFile.files[0];
    if (!f) return;
    const options = { target: picked("target"), avoid: picked("avoid") };
    if (val(floorMargin) !== undefined) options.floor_margin = val(floorMargin);
    if (val(avoidMargin) !== undefined) options.avoid_margin = val(avoidMargin);
    const fd = new FormData();
    fd.append("file", f, f.name);
    fd.append("options", JSON.stringify(options));
    fill(importReport, h("p.hint", {}, "Importing…"));
    clearErrors();
    try {
      imported = await api("/v1/imports", { method: "POST", body: fd });
      const r = imported.import;
      fill(importReport, h("table.kv", {},
        h("caption", {}, `Imported ${f.name}: the problem is ready to plan`),
        h("tbody", {},
          kv("Grid", `${r.grid.nx} × ${r.grid.ny} nodes, cell ${num(r.grid.cell[0])} × ${num(r.grid.cell[1])} mm`),
          kv("Target volume", `${num(r.target_volume)} mm³`),
          kv("Tissue above the objective", `${num(r.original_volume)} mm³`),
          kv("Columns meeting the target", r.target_columns),
          kv("Unreachable columns", r.unreachable_columns))),
        r.warnings.length ? h("ul.warn", {}, r.warnings.map((w) => h("li", {}, w))) : null);
    } catch (e) {
      imported = null;
      fill(importReport);
      showError(e);
    }
  });

  function planner() {
    const p = { kind: kindSel.value };
    for (const [k, inp] of Object.entries(paramInputs)) {
      const v = val(inp);
      if (v !== undefined) p[k] = v;
    }
    return p;
  }

  function plantSpec() {
    const p = {};
    for (const [k, inp] of Object.entries(plant)) {
      const v = val(inp);
      if (v !== undefined) p[k] = v;
    }
    return Object.keys(p).length ? p : null;
  }

  /** {scenario} or {problem}, or throws a message for the user. */
  function problemPart() {
    const s = source();
    if (s === "scenario") {
      if (!scenarioSel.value) throw new FormError("scenario", "pick a scenario");
      return { scenario: scenarioSel.value };
    }
    if (s === "json") {
      if (!problemFromFile) throw new FormError("problem", "choose a problem JSON file");
      return { problem: problemFromFile.problem };
    }
    if (!imported) throw new FormError("problem", "import the image first (pick its target, then Import)");
    return { problem: imported.problem };
  }

  async function tissueOf(part) {
    if (part.problem) return part.problem.tissue;
    return (await api(`/v1/scenarios/${encodeURIComponent(part.scenario)}`)).tissue;
  }

  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    clearErrors();
    try {
      const body = Object.assign(problemPart(), { planner: planner() });
      const sd = val(seed);
      if (sd !== undefined) body.seed = sd;
      const control = { mode: modeSel.value };
      if (modeSel.value === "feedback") {
        const p = plantSpec();
        if (p) {
          if (p.beta === undefined || p.phi === undefined) Object.assign(p, pick(await tissueOf(body), p));
          control.plant = p;
        }
        if (identify.checked) control.identify = true;
      }
      body.control = control;
      submit.disabled = true;
      const job = await api("/v1/jobs", { method: "POST", json: body });
      go(`/jobs/${job.id}`);
    } catch (err) {
      showError(err);
    } finally {
      submit.disabled = false;
    }
  });

  startSession.addEventListener("click", async () => {
    clearErrors();
    try {
      const body = Object.assign(problemPart(), { planner: planner() });
      const sd = val(seed);
      if (sd !== undefined) body.seed = sd;
      const p = plantSpec() || {};
      // /advance needs a plant: the problem's own tissue unless the form says otherwise.
      body.plant = Object.assign(pick(await tissueOf(body), p), p);
      if (identify.checked) body.identify = true;
      startSession.disabled = true;
      const s = await api("/v1/sessions", { method: "POST", json: body });
      go(`/sessions/${s.id}`);
    } catch (err) {
      showError(err);
    } finally {
      startSession.disabled = false;
    }
  });

  function clearErrors() {
    fill(errors);
    for (const el of form.querySelectorAll("[aria-invalid]")) el.removeAttribute("aria-invalid");
  }

  // Validation errors name JSON paths (planner.k_f, control.plant.beta): mark those inputs.
  function showError(e) {
    if (disposed) return;
    const list = e instanceof ApiError ? e.fieldErrors : e instanceof FormError ? [{ field: e.field, message: e.message }] : [];
    for (const fe of list) {
      const el = form.querySelector(`[data-path="${CSS.escape(fe.field)}"]`);
      if (el) el.setAttribute("aria-invalid", "true");
    }
    fill(errors, h("p.err", {}, e.message), list.length ? h("ul", {}, list.map((fe) => h("li", {}, h("code", {}, fe.field || "(body)"), ": ", fe.message))) : null);
  }

  return { dispose() { disposed = true; } };
}

class FormError extends Error {
  constructor(field, message) { super(message); this.field = field; }
}

function pick(tissue, given) {
  return { beta: given.beta !== undefined ? given.beta : tissue.beta, phi: given.phi !== undefined ? given.phi : tissue.phi };
}

function kv(k, v) {
  return h("tr", {}, h("th", { scope: "row" }, k), h("td", {}, v));
}

