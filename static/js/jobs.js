// "/jobs": the job list, newest first, paged with the service's cursors, filtered by state.

import { api } from "./api.js";
import { h, fill, age, num } from "./util.js";

const PAGE = 20;

export function jobsPage(root) {
  let disposed = false;
  // `?limit=N` sets the page size (the service refuses one past its maximum, and says so).
  const asked = Number(new URLSearchParams(location.search).get("limit"));
  const size = Number.isInteger(asked) && asked >= 1 ? asked : PAGE;
  const cursors = [null]; // cursor of each page seen so far; the last is the current page's
  const stateSel = h("select", { id: "jobs-state" }, h("option", { value: "" }, "any"), ["queued", "running", "succeeded", "failed", "cancelled"].map((s) => h("option", { value: s }, s)));
  const body = h("tbody");
  const table = h("table.list", { testid: "jobs-table" },
    h("caption", {}, "Jobs, newest first"),
    h("thead", {}, h("tr", {}, ["Job", "State", "Planner", "Scenario", "Age", "Best C*", "Cuts"].map((c) => h("th", { scope: "col" }, c)))),
    body);
  const prev = h("button", { type: "button", testid: "jobs-newer", disabled: true }, "Newer");
  const next = h("button", { type: "button", testid: "jobs-older", disabled: true }, "Older");
  const note = h("p.err", { role: "alert" });
  fill(root, h("h1", {}, "Jobs"),
    h("div.row", {}, h("div.field", {}, h("label", { for: "jobs-state" }, "State"), stateSel)),
    table, h("p.buttons", {}, prev, next), note);

  let nextCursor = null;
  async function load() {
    const q = new URLSearchParams({ limit: String(size) });
    const c = cursors[cursors.length - 1];
    if (c) q.set("cursor", c);
    if (stateSel.value) q.set("state", stateSel.value);
    try {
      const page = await api(`/v1/jobs?${q}`);
      if (disposed) return;
      note.textContent = "";
      nextCursor = page.next_cursor;
      fill(body, page.items.length ? page.items.map(row) : h("tr", {}, h("td", { colspan: 7 }, "No jobs yet.")));
      prev.disabled = cursors.length < 2;
      next.disabled = !nextCursor;
    } catch (e) {
      if (!disposed) note.textContent = e.message;
    }
  }
  function row(j) {
    return h("tr", {},
      h("td", {}, h("a", { href: `/jobs/${j.id}`, "data-link": true }, h("code", {}, j.id.slice(0, 8)))),
      h("td", {}, h("span.state", { "data-state": j.state }, j.state)),
      h("td", {}, j.planner || "default"),
      h("td", {}, j.scenario || "(problem)"),
      h("td", {}, h("time", { datetime: j.created_at, title: j.created_at }, age(j.created_at))),
      h("td", {}, num(j.progress.best_cost)),
      h("td", {}, j.progress.cuts));
  }
  next.addEventListener("click", () => { if (nextCursor) { cursors.push(nextCursor); load(); } });
  prev.addEventListener("click", () => { if (cursors.length > 1) { cursors.pop(); load(); } });
  stateSel.addEventListener("change", () => { cursors.length = 1; load(); });
  load();
  const timer = setInterval(() => { if (cursors.length === 1) load(); }, 5000);
  return { dispose() { disposed = true; clearInterval(timer); } };
}
