// Helpers of the browser tests: the service under test (the release binary, started on
// 127.0.0.1:0 with a temporary data directory), Chromium, and a page guard that fails a test
// on any console error, page error, or request to a host other than the service.

import { spawn } from "node:child_process";
import { mkdtempSync, mkdirSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";

export const HERE = dirname(fileURLToPath(import.meta.url));
export const REPO = join(HERE, "..", "..");
export const ARTIFACTS = process.env.E2E_ARTIFACTS || join(HERE, "artifacts");

/** The service's Content-Security-Policy for pages, as the access layer sends it; a
 * document that comes without one gets this one, so the UI is always tested under it. */
export const CSP = "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:";

/** Starts `ablation-planner serve` on a free port; resolves when it says where it listens. */
export async function startServer(extra = []) {
  const bin = process.env.ABLATION_BIN;
  if (!bin) throw new Error("set ABLATION_BIN to the release binary (run.sh does)");
  const data = mkdtempSync(join(tmpdir(), "ablation-e2e-"));
  const child = spawn(bin, ["serve", "--bind", "127.0.0.1:0", "--data-dir", data, "--workers", "2", ...extra], {
    env: { ...process.env, RUST_LOG: "warn" },
    stdio: ["ignore", "pipe", "inherit"],
  });
  const url = await new Promise((resolve, reject) => {
    const timer = setTimeout(() => reject(new Error("the service did not start in 20 s")), 20000);
    let out = "";
    child.stdout.on("data", (b) => {
      out += b;
      const m = /listening on (\S+)/.exec(out);
      if (m) { clearTimeout(timer); resolve(`http://${m[1]}`); }
    });
    child.on("exit", (code) => { clearTimeout(timer); reject(new Error(`the service exited (${code}) before listening`)); });
  });
  return {
    url,
    async stop() {
      if (child.exitCode === null) {
        const done = new Promise((r) => child.once("exit", r));
        child.kill("SIGTERM");
        const t = setTimeout(() => child.kill("SIGKILL"), 10000);
        await done;
        clearTimeout(t);
      }
      rmSync(data, { recursive: true, force: true });
    },
  };
}

export function launch() {
  return chromium.launch({
    executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
    args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update", "--disable-sync"],
  });
}

/**
 * A fresh context and page on `base` at 1280 x 900. `guard.check()` throws on any console
 * error or 4xx/5xx response (except those matching `allow`), page error, or request that
 * left the service;
 * `guard.bytes()` sums the encoded (transferred) body sizes of every response so far.
 */
export async function openPage(browser, base, { allow = [] } = {}) {
  const context = await browser.newContext({ viewport: { width: 1280, height: 900 }, acceptDownloads: true });
  const page = await context.newPage();
  const origin = new URL(base).origin;
  const problems = [];
  const responses = [];
  page.on("console", (m) => {
    if (m.type() === "error" && !allow.some((re) => re.test(m.text()))) problems.push(`console error: ${m.text()}`);
  });
  page.on("pageerror", (e) => problems.push(`page error: ${e.message}`));
  page.on("requestfinished", (r) => responses.push(r));
  // A failed load is a console error in a desktop browser (headless Chromium does not always
  // log it, nor ask for /favicon.ico): counted here whatever the browser logs.
  page.on("response", (r) => {
    if (r.status() < 400) return;
    const text = `Failed to load resource: the server responded with a status of ${r.status()} (${r.request().method()} ${new URL(r.url()).pathname})`;
    if (!allow.some((re) => re.test(text))) problems.push(`console error: ${text}`);
  });
  await context.route("**/*", async (route) => {
    const req = route.request();
    if (new URL(req.url()).origin !== origin) {
      problems.push(`request left the service: ${req.method()} ${req.url()}`);
      return route.abort("blockedbyclient");
    }
    if (req.resourceType() === "document") {
      const r = await route.fetch();
      // The service's own policy where it sends one; else the one it will send.
      const headers = r.headers();
      if (!headers["content-security-policy"]) headers["content-security-policy"] = CSP;
      return route.fulfill({ response: r, headers });
    }
    return route.continue();
  });
  return {
    context,
    page,
    check() {
      if (problems.length) throw new Error(problems.join("\n"));
    },
    async bytes() {
      let total = 0;
      const by = [];
      for (const r of responses) {
        const s = await r.sizes();
        total += s.responseBodySize + s.responseHeadersSize;
        by.push([new URL(r.url()).pathname, s.responseBodySize]);
      }
      return { total, by };
    },
    async close() { await context.close(); },
  };
}

export async function shot(page, name) {
  mkdirSync(ARTIFACTS, { recursive: true });
  await page.screenshot({ path: join(ARTIFACTS, `${name}.png`), fullPage: true });
}

/** Waits until the element of test id `id` has been drawn by Plotly. */
export async function drawn(page, id, timeout = 30000) {
  await page.locator(`[data-testid="${id}"] .main-svg, [data-testid="${id}"][data-drawn="true"]`).first().waitFor({ timeout });
}
