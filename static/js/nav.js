// Navigation inside the app (kept apart from app.js so pages need not import the router).

/** Goes to `path` without a reload; app.js renders the page. */
export function go(path) {
  history.pushState(null, "", path);
  window.dispatchEvent(new Event("app:navigate"));
}
