// The app: a client-side router over the pages the service answers with this document
// (/, /jobs, /jobs/{id}, /sessions/{id}), and the API-key field shown when the service
// answers 401.

import { apiKey, onUnauthorized, setApiKey } from "./api.js";
import { h, fill } from "./util.js";
import { go } from "./nav.js";
import { planPage } from "./plan.js";
import { jobsPage } from "./jobs.js";
import { jobPage } from "./job.js";
import { sessionPage } from "./session.js";

const main = document.getElementById("main");
let current = null; // {dispose()} of the page on screen

const ROUTES = [
  [/^\/$/, () => planPage],
  [/^\/jobs\/?$/, () => jobsPage],
  [/^\/jobs\/([^/]+)$/, () => jobPage],
  [/^\/sessions\/([^/]+)$/, () => sessionPage],
];

function route() {
  if (current && current.dispose) current.dispose();
  current = null;
  const path = location.pathname;
  for (const [re, page] of ROUTES) {
    const m = re.exec(path);
    if (m) {
      const args = m.slice(1).map(decodeURIComponent);
      fill(main);
      current = page()(main, ...args) || null;
      markNav(path);
      return;
    }
  }
  fill(main, h("h1", {}, "Not found"), h("p", {}, "No page ", h("code", {}, path), ". ", h("a", { href: "/", "data-link": true }, "Plan a job")));
}

function markNav(path) {
  for (const a of document.querySelectorAll("nav a[data-link]")) {
    const here = a.getAttribute("href") === "/" ? path === "/" : path.startsWith(a.getAttribute("href"));
    if (here) a.setAttribute("aria-current", "page");
    else a.removeAttribute("aria-current");
  }
}

window.addEventListener("app:navigate", () => {
  route();
  main.focus();
});

document.addEventListener("click", (e) => {
  const a = e.target.closest && e.target.closest("a[data-link]");
  if (!a || e.defaultPrevented || e.button !== 0 || e.metaKey || e.ctrlKey || e.shiftKey) return;
  e.preventDefault();
  go(a.getAttribute("href"));
});
window.addEventListener("popstate", route);

// The API key: asked for on the first 401, kept in sessionStorage (this tab only).
const keyForm = document.getElementById("key-form");
const keyInput = document.getElementById("api-key");
const keyNote = document.getElementById("key-note");
function showKey(note) {
  keyForm.hidden = false;
  keyNote.textContent = note || "";
}
onUnauthorized(() => {
  showKey(apiKey() ? "That key was refused." : "This service needs an API key.");
  if (document.activeElement === document.body || document.activeElement === main) keyInput.focus();
});
keyForm.addEventListener("submit", (e) => {
  e.preventDefault();
  setApiKey(keyInput.value.trim());
  keyNote.textContent = keyInput.value.trim() ? "Key set for this tab." : "Key cleared.";
  route();
});
if (apiKey()) {
  keyInput.value = apiKey();
  showKey("");
}

route();
