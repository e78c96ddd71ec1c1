// The browser UI end to end in headless Chromium, against the release binary (ABLATION_BIN).
// Every test fails on a console error, a page error, or a request that leaves the service;
// each flow leaves a screenshot in artifacts/ (git-ignored).

import { after, before, test } from "node:test";
import assert from "node:assert/strict";
import { join } from "node:path";
import { writeFileSync, mkdirSync } from "node:fs";
import { ARTIFACTS, REPO, drawn, launch, openPage, shot, startServer } from "./lib.mjs";

let server, browser;
const weights = {};

before(async () => {
  server = await startServer();
  browser = await launch();
});

after(async () => {
  if (browser) await browser.close();
  if (server) await server.stop();
  mkdirSync(ARTIFACTS, { recursive: true });
  writeFileSync(join(ARTIFACTS, "page-weight.json"), JSON.stringify(weights, null, 2));
  for (const [k, v] of Object.entries(weights)) console.log(`page weight ${k}: ${v.total} bytes (${v.requests} responses)`);
});

/** Opens `path`, runs `fn(page)`, then checks the guard (and closes the context). */
async function withPage(path, fn, opts = {}, base = server.url) {
  const g = await openPage(browser, base, opts);
  try {
    await g.page.goto(base + path);
    await fn(g.page, g);
    g.check();
  } finally {
    await g.close();
  }
}

const state = (page) => page.getByTestId("job-state");

async function waitState(page, re, timeout = 60000) {
  await assert.doesNotReject(state(page).filter({ hasText: re }).waitFor({ timeout }), `job state never matched ${re}`);
}

async function pickScenario(page, name) {
  await page.getByTestId("scenario-select").locator(`option[value="${name}"]`).waitFor({ state: "attached" });
  await page.getByTestId("scenario-select").selectOption(name);
}

test("the pages run under the Content-Security-Policy: an inline script is refused", async () => {
  // The refusal is logged as a console error: allowed here, and only this one.
  await withPage("/", async (page) => {
    const violated = await page.evaluate(() => new Promise((resolve) => {
      document.addEventListener("securitypolicyviolation", (e) => resolve(e.effectiveDirective), { once: true });
      const s = document.createElement("script");
      s.textContent = "window.__inline = true";
      document.head.append(s);
      setTimeout(() => resolve(null), 2000);
    }));
    assert.equal(violated, "script-src-elem");
    assert.equal(await page.evaluate(() => window.__inline), undefined);
  }, { allow: [/inline script violates the following Content Security Policy directive 'script-src 'self''/] });
});

test("every page links a favicon the service serves, and logs no error", async () => {
  const r = await fetch(`${server.url}/v1/jobs`, {
    method: "POST",
    headers: { "content-type": "application/json" },
    body: JSON.stringify({ scenario: "square-well", planner: { k_f: 200, max_rounds: 1 } }),
  });
  assert.equal(r.status, 202);
  const job = await r.json();
  const s = await fetch(`${server.url}/v1/sessions`, {
    method: "POST",
    headers: { "content-type": "application/json" },
    body: JSON.stringify({ scenario: "square-well", planner: { k_f: 200 } }),
  });
  assert.equal(s.status, 201);
  const session = await s.json();
  for (const path of ["/", "/jobs", `/jobs/${job.id}`, `/sessions/${session.id}`]) {
    await withPage(path, async (page) => {
      await page.waitForLoadState("networkidle");
      const href = await page.locator('link[rel="icon"]').getAttribute("href");
      assert.equal(href, "/favicon.ico", path);
      const icon = await page.request.get(server.url + href);
      assert.equal(icon.status(), 200, `${path}: ${href}`);
      assert.match(icon.headers()["content-type"], /^image\//, path);
      assert.ok((await icon.body()).length > 0, path);
    });
  }
});

test("plan a 2-D scenario from the form: it succeeds and its plots are drawn", async () => {
  await withPage("/", async (page, g) => {
    await pickScenario(page, "square-well");
    const w = await g.bytes();
    weights["/"] = { total: w.total, requests: w.by.length, by: w.by };
    await shot(page, "1-new-plan");
    // Every control of the form has a label, and the keyboard reaches the submit button.
    const unlabelled = await page.evaluate(() => [...document.querySelectorAll("input, select, textarea")]
      .filter((el) => !el.hidden && el.type !== "hidden" && el.labels.length === 0 && !el.getAttribute("aria-label"))
      .map((el) => el.outerHTML));
    assert.deepEqual(unlabelled, []);
    let reached = false;
    for (let i = 0; i < 60 && !reached; i++) {
      await page.keyboard.press("Tab");
      reached = await page.evaluate(() => document.activeElement && document.activeElement.dataset.testid === "submit-plan");
    }
    assert.ok(reached, "Tab never reached the Plan button");
    await page.getByLabel("Planner", { exact: true }).selectOption("graph-search");
    await page.getByLabel("k_f: tree size per round").fill("2000");
    await page.getByLabel("Max rounds").fill("3");
    await page.getByTestId("submit-plan").click();
    await page.waitForURL(/\/jobs\/[0-9a-f-]{36}$/);
    await waitState(page, /succeeded/);
    await drawn(page, "plot-profile");
    await drawn(page, "plot-error-histogram");
    // The profile holds the four surfaces and the beams: at least five line traces.
    assert.ok(await page.locator('[data-testid="plot-profile"] .scatterlayer .trace').count() >= 5);
    assert.match(await page.getByTestId("metrics-table").innerText(), /C\* \(cost\)/);
    const rows = await page.locator('[data-testid="cuts-table"] tbody tr').count();
    assert.ok(rows > 0, "no cut listed");
    // Sorting by power puts the rows in order of power.
    await page.getByRole("button", { name: "Power (W)" }).click();
    const powers = (await page.locator('[data-testid="cuts-table"] tbody tr td:last-child').allInnerTexts()).map(Number);
    assert.deepEqual(powers, [...powers].sort((a, b) => a - b));
    await shot(page, "2-result-2d");
    // The job list shows it.
    await page.getByRole("link", { name: "Jobs" }).click();
    await page.locator('[data-testid="jobs-table"] tbody tr').filter({ hasText: "square-well" }).first().waitFor();
    assert.match(await page.getByTestId("jobs-table").innerText(), /succeeded/);
    await shot(page, "3-jobs");
  });
});

test("a 3-D result page: heatmaps of objective, surface and error, histogram, metrics", async () => {
  let id;
  await withPage("/", async (page) => {
    await pickScenario(page, "tumor-3d");
    await page.getByLabel("Planner", { exact: true }).selectOption("graph-search");
    // Quick: small trees, three rounds, no nonlinear debulking (a second or so).
    await page.getByLabel("k_f: tree size per round").fill("2000");
    await page.getByLabel("Max rounds").fill("3");
    await page.getByLabel("Debulk first").selectOption("none");
    await page.getByTestId("submit-plan").click();
    await page.waitForURL(/\/jobs\/[0-9a-f-]{36}$/);
    id = page.url().split("/").pop();
    await waitState(page, /succeeded/, 120000);
  });
  // A deep link in a fresh browser context: the page weight of a 3-D job page.
  await withPage(`/jobs/${id}`, async (page, g) => {
    await waitState(page, /succeeded/);
    await drawn(page, "plot-surface");
    assert.equal(await page.locator('[data-testid="plot-surface"] .main-svg').count() >= 3, true, "three heatmaps");
    await drawn(page, "plot-error-histogram");
    await page.getByTestId("metrics-table").waitFor();
    assert.ok(await page.locator('[data-testid="cuts-table"] thead th').count() === 6, "3-D cut columns");
    await page.waitForLoadState("networkidle");
    const w = await g.bytes();
    weights["/jobs/{id} (3-D)"] = { total: w.total, requests: w.by.length, by: w.by };
    await shot(page, "4-result-3d");
  });
});

test("live progress from the event stream, then cancel", async () => {
  await withPage("/", async (page) => {
    await pickScenario(page, "tumor-3d");
    await page.getByLabel("Planner", { exact: true }).selectOption("graph-search");
    // Minutes of work unless cancelled: large trees, many rounds (k_f 2e5 keeps the
    // estimate, about 1.5 GiB, under the server's --max-job-memory of 4 GiB).
    await page.getByLabel("k_f: tree size per round").fill("200000");
    await page.getByLabel("Max rounds").fill("500");
    await page.getByLabel("Debulk first").selectOption("none");
    const events = page.waitForRequest((r) => r.url().endsWith("/events"));
    await page.getByTestId("submit-plan").click();
    await page.waitForURL(/\/jobs\/[0-9a-f-]{36}$/);
    await events;
    await waitState(page, /running/);
    // Progress arrives over the stream: nodes expanded grows past zero.
    await page.getByTestId("job-progress").filter({ hasText: /Nodes expanded\s*[1-9]/ }).waitFor({ timeout: 30000 });
    // The C* curve grows from the stream's progress events (drawn from two points on).
    await drawn(page, "plot-progress");
    const points = '[data-testid="plot-progress"] .scatterlayer .trace .point';
    const n0 = await page.locator(points).count();
    await page.waitForFunction(([sel, n]) => document.querySelectorAll(sel).length > n, [points, n0], { timeout: 15000 });
    await shot(page, "5-running");
    await page.getByTestId("cancel-job").click();
    await waitState(page, /cancelled/);
    assert.equal(await page.getByTestId("cancel-job").isVisible(), false);
    await shot(page, "6-cancelled");
  });
});

test("a feedback session: three steps on the simulated plant", async () => {
  await withPage("/", async (page) => {
    await pickScenario(page, "square-well");
    await page.getByLabel("Planner", { exact: true }).selectOption("graph-search");
    // In a session each step is one re-plan: small trees keep a step to tens of ms.
    await page.getByLabel("k_f: tree size per round").fill("1000");
    await page.getByTestId("start-session").click();
    await page.waitForURL(/\/sessions\/[0-9a-f-]{36}$/);
    const count = page.getByTestId("session-step-count");
    await count.filter({ hasText: /^0$/ }).waitFor();
    for (const n of [1, 2, 3]) {
      await page.getByTestId("session-advance").click();
      await count.filter({ hasText: new RegExp(`^${n}$`) }).waitFor({ timeout: 60000 });
    }
    await drawn(page, "plot-cost-history");
    await drawn(page, "plot-session-surface");
    // C* history: step 0 (initial) and three steps.
    const pts = await page.locator('[data-testid="plot-cost-history"] .scatterlayer .trace').first().locator(".point").count();
    assert.equal(pts, 4);
    assert.match(await page.getByTestId("estimate").innerText(), /identification off|β/);
    await shot(page, "7-session");
  });
});

// A session that observes every 4 cuts: the page draws the whole pending batch on the
// surface (the next cut bold, the rest of its batch dashed), says how many cuts the next
// advance executes, counts cuts and observations apart, and shows the box the batch was
// planned for.
test("a session that observes in batches draws the whole pending batch", async () => {
  const created = await fetch(server.url + "/v1/sessions", {
    method: "POST", headers: { "content-type": "application/json" },
    body: JSON.stringify({ scenario: "square-well", planner: { kind: "graph-search", k_f: 1000 }, observe_every: 4, plant: { beta: 2.9, phi: 1.9 }, seed: 3 }),
  }).then((r) => r.json());
  const n = created.next_cuts.length;
  assert.ok(n >= 2 && n <= 4, `a batch of 2 to 4 cuts: ${n}`);
  await withPage(`/sessions/${created.id}`, async (page) => {
    const traces = () => page.evaluate(() => (document.querySelector('[data-testid="plot-session-surface"]').data || []).map((t) => t.name));
    await drawn(page, "plot-session-surface");
    assert.deepEqual((await traces()).filter((t) => /next cut|rest of the batch/.test(t)), [`rest of the batch (${n - 1})`, "next cut"]);
    // The beams of the rest of the batch: one segment (3 entries: top, bottom, gap) a cut.
    const rest = await page.evaluate(() => document.querySelector('[data-testid="plot-session-surface"]').data.find((t) => /rest of the batch/.test(t.name)).x.length);
    assert.equal(rest, 3 * (n - 1));
    assert.match(await page.getByTestId("session-next").innerText(), new RegExp(`^Next batch: ${n} cuts before the next observation`));
    assert.match(await page.getByTestId("session-next").innerText(), /planned for β in \[/);
    assert.equal(await page.getByTestId("session-advance").innerText(), `Advance ${n} cuts`);
    await page.getByTestId("session-observation-count").filter({ hasText: /^0$/ }).waitFor();
    await page.getByTestId("session-advance").click();
    await page.getByTestId("session-step-count").filter({ hasText: new RegExp(`^${n}$`) }).waitFor({ timeout: 60000 });
    await page.getByTestId("session-observation-count").filter({ hasText: /^1$/ }).waitFor();
    const after = await fetch(`${server.url}/v1/sessions/${created.id}`).then((r) => r.json());
    assert.equal(after.observations, 1);
    assert.equal(after.cuts_done, n);
    if (!after.done && after.next_cuts.length > 1) {
      await page.waitForFunction((m) => (document.querySelector('[data-testid="plot-session-surface"]').data || []).some((t) => t.name === `rest of the batch (${m})`), after.next_cuts.length - 1);
    }
    assert.match(await page.getByTestId("estimate").innerText(), /Current: β/);
    await shot(page, "13-session-batch");
  });
});

// A session that identifies the tissue: the page reads its steps from the paged /steps
// (forced to two a page here, so that it must follow the service's `next` links) and shows
// each step's estimate and credible box.
test("a session page reads paged steps and shows each step's estimate and box", async () => {
  const created = await fetch(server.url + "/v1/sessions", {
    method: "POST", headers: { "content-type": "application/json" },
    body: JSON.stringify({ scenario: "square-well", planner: { kind: "graph-search", k_f: 1000 }, identify: true, plant: { beta: 2.9, phi: 1.9 } }),
  }).then((r) => r.json());
  assert.ok(created.identification, "the session identifies");
  for (let i = 0; i < 3; i++) {
    const r = await fetch(`${server.url}/v1/sessions/${created.id}/advance`, { method: "POST" });
    assert.equal(r.status, 200);
  }
  const g = await openPage(browser, server.url);
  try {
    const pages = [];
    await g.page.route((u) => u.pathname === `/v1/sessions/${created.id}/steps`, async (route) => {
      const u = new URL(route.request().url());
      pages.push(u.searchParams.get("after"));
      u.searchParams.set("limit", "2");
      await route.continue({ url: u.toString() });
    });
    await g.page.goto(`${server.url}/sessions/${created.id}`);
    await g.page.getByTestId("session-step-count").filter({ hasText: /^3$/ }).waitFor();
    const rows = g.page.locator('[data-testid="estimate"] tbody tr');
    await rows.nth(2).waitFor();
    assert.equal(await rows.count(), 3);
    const text = await g.page.getByTestId("estimate").innerText();
    // Each row: the estimate ± its sd and its box [lo, hi] for beta and phi.
    assert.match(text, /±/);
    assert.match(text, /\[\d+(\.\d+)?, \d+(\.\d+)?\]/);
    await drawn(g.page, "plot-estimate");
    await drawn(g.page, "plot-cost-history");
    assert.deepEqual(pages, ["0", "2"]);
    await shot(g.page, "12-session-estimate");
    g.check();
  } finally {
    await g.close();
  }
});

test("upload an RTSTRUCT and a NIfTI label map: pick target and avoid from what they hold, import, plan", async () => {
  await withPage("/", async (page) => {
    await page.getByLabel("Imaging (NIfTI or RTSTRUCT)").check();
    // An RT Structure Set lists its ROIs; one with no closed contour cannot be picked.
    await page.getByTestId("image-file").setInputFiles(join(REPO, "tests/data/imaging/rtstruct.dcm"));
    await page.getByTestId("label-table").filter({ hasText: "GTV" }).waitFor();
    assert.equal(await page.getByLabel("4 Marker is target").isDisabled(), true);
    assert.equal(await page.getByLabel("1 GTV is target").isChecked(), true);
    await page.getByLabel("avoid 2 Vessel").check();
    await page.getByTestId("import-image").click();
    await page.getByTestId("import-report").filter({ hasText: "Imported rtstruct.dcm" }).waitFor();
    await shot(page, "8a-import-rtstruct");
    await page.getByTestId("image-file").setInputFiles(join(REPO, "tests/data/imaging/ras_iso.nii.gz"));
    const table = page.getByTestId("label-table").filter({ hasText: "label 1" });
    await table.waitFor();
    assert.match(await table.innerText(), /label 2/);
    assert.match(await table.innerText(), /label 3/);
    await page.getByTestId("import-image").click();
    await page.getByTestId("import-report").filter({ hasText: "Imported" }).waitFor();
    await shot(page, "8-import");
    await page.getByLabel("Planner", { exact: true }).selectOption("graph-search");
    await page.getByLabel("k_f: tree size per round").fill("2000");
    await page.getByLabel("Max rounds").fill("3");
    await page.getByLabel("Debulk first").selectOption("none");
    await page.getByTestId("submit-plan").click();
    await page.waitForURL(/\/jobs\/[0-9a-f-]{36}$/);
    await waitState(page, /succeeded/, 120000);
    await drawn(page, "plot-surface");
    // An imported problem has a frame: its result goes back out as NIfTI.
    const dl = page.waitForEvent("download");
    await page.getByTestId("download-nifti").click();
    assert.match((await dl).suggestedFilename(), /\.nii\.gz$/);
    // It came from an image, so it goes back as RTSTRUCT and SEG too.
    for (const [testid, ext] of [["download-rtstruct", /\.rtstruct\.dcm$/], ["download-seg", /\.seg\.dcm$/]]) {
      const d = page.waitForEvent("download");
      await page.getByTestId(testid).click();
      assert.match((await d).suggestedFilename(), ext);
    }
    await shot(page, "9-import-result");
  });
});

test("the job list pages with the service's cursors", async () => {
  // Four jobs ran on this server by now (2-D, two 3-D, the upload) and one was cancelled.
  await withPage("/jobs?limit=2", async (page) => {
    const rows = page.locator('[data-testid="jobs-table"] tbody tr');
    await rows.first().waitFor();
    assert.equal(await rows.count(), 2);
    const firstId = () => rows.first().locator("td").first().innerText();
    const top = await firstId();
    assert.equal(await page.getByTestId("jobs-newer").isDisabled(), true);
    await page.getByTestId("jobs-older").click();
    await page.locator('[data-testid="jobs-newer"]:enabled').waitFor();
    assert.notEqual(await firstId(), top);
    assert.equal(await rows.count(), 2);
    await shot(page, "11-jobs-page-2");
    await page.getByTestId("jobs-newer").click();
    await page.locator('[data-testid="jobs-newer"]:disabled').waitFor();
    assert.equal(await firstId(), top);
  });
});

test("with an API key: the page asks for it and sends it on every request, the stream too", async () => {
  const keyed = await startServer(["--api-key", "e2e-secret"]);
  try {
    // Only the first, keyless answers are 401: Chromium logs each as a console error.
    const allow = [/status of 401/];
    await withPage("/", async (page) => {
      await page.getByTestId("api-key").waitFor();
      await shot(page, "10-api-key");
      await page.getByTestId("api-key").fill("e2e-secret");
      const unauth = [];
      page.on("request", (r) => {
        if (new URL(r.url()).pathname.startsWith("/v1/") && r.headers()["authorization"] !== "Bearer e2e-secret") unauth.push(r.url());
      });
      await page.getByRole("button", { name: "Use key" }).click();
      await pickScenario(page, "square-well");
      // Big enough to be running when the page first asks (a job already finished by then
      // opens no stream: the page shows its result at once), small enough to end in seconds.
      await page.getByLabel("k_f: tree size per round").fill("100000");
      await page.getByLabel("Max rounds").fill("3");
      const events = page.waitForRequest((r) => r.url().endsWith("/events"));
      await page.getByTestId("submit-plan").click();
      const ev = await events;
      assert.equal(ev.headers()["authorization"], "Bearer e2e-secret");
      await waitState(page, /succeeded/);
      await drawn(page, "plot-profile");
      assert.deepEqual(unauth, []);
      assert.equal(await page.evaluate(() => sessionStorage.getItem("ablation-api-key")), "e2e-secret");
    }, { allow }, keyed.url);
  } finally {
    await keyed.stop();
  }
});
