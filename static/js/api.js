// The service's API from the browser: every request carries the API key (kept in
// sessionStorage for this tab) when there is one; a 401 asks for it. The event stream is
// read with fetch() so that it carries the key too (EventSource cannot send headers).

const KEY = "ablation-api-key";
const listeners = new Set();

export function apiKey() {
  return sessionStorage.getItem(KEY) || "";
}

export function setApiKey(k) {
  if (k) sessionStorage.setItem(KEY, k);
  else sessionStorage.removeItem(KEY);
}

/** Called with no argument whenever the service answers 401. */
export function onUnauthorized(fn) {
  listeners.add(fn);
}

/** An error answer of the service, with the problem+json it sent. */
export class ApiError extends Error {
  constructor(status, problem) {
    const detail = (problem && (problem.detail || problem.title)) || `HTTP ${status}`;
    super(detail);
    this.status = status;
    this.problem = problem || null;
  }
  /** [{field, message}] of a validation error. */
  get fieldErrors() {
    return (this.problem && Array.isArray(this.problem.errors)) ? this.problem.errors : [];
  }
}

function headers(extra) {
  const hd = new Headers(extra || {});
  const k = apiKey();
  if (k) hd.set("Authorization", "Bearer " + k);
  return hd;
}

async function check(r) {
  if (r.ok) return r;
  let problem = null;
  try { problem = await r.json(); } catch (_) { problem = null; }
  if (r.status === 401) listeners.forEach((fn) => fn());
  throw new ApiError(r.status, problem);
}

/** fetch() with the key; JSON bodies are sent as JSON. Resolves to the Response. */
export async function raw(path, opts = {}) {
  const init = Object.assign({}, opts);
  init.headers = headers(opts.headers);
  if (opts.json !== undefined) {
    init.body = JSON.stringify(opts.json);
    init.headers.set("Content-Type", "application/json");
    delete init.json;
  }
  return check(await fetch(path, init));
}

/** The JSON answer of `path` (null for 204). */
export async function api(path, opts = {}) {
  const r = await raw(path, opts);
  if (r.status === 204) return null;
  return r.json();
}

/**
 * Reads the server-sent events of `path`, calling onEvent({event, data, id}) for each, until
 * the stream ends or `signal` aborts. SSE is parsed here: lines `field: value`, events
 * separated by a blank line, `data` lines joined by newlines.
 */
export async function events(path, onEvent, signal) {
  const r = await raw(path, { headers: { Accept: "text/event-stream" }, signal });
  const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
  let buf = "";
  let ev = { event: "message", data: [], id: null };
  const flushLine = (line) => {
    if (line === "") {
      if (ev.data.length) onEvent({ event: ev.event, data: ev.data.join("\n"), id: ev.id });
      ev = { event: "message", data: [], id: null };
      return;
    }
    if (line.startsWith(":")) return;
    const i = line.indexOf(":");
    const name = i < 0 ? line : line.slice(0, i);
    let value = i < 0 ? "" : line.slice(i + 1);
    if (value.startsWith(" ")) value = value.slice(1);
    if (name === "event") ev.event = value;
    else if (name === "data") ev.data.push(value);
    else if (name === "id") ev.id = value;
  };
  for (;;) {
    const { value, done } = await reader.read();
    if (done) break;
    buf += value;
    let nl;
    while ((nl = buf.search(/\r\n|\r|\n/)) >= 0) {
      // A chunk that ends in "\r" may continue with "\n": wait for it.
      if (nl === buf.length - 1 && buf.endsWith("\r")) break;
      const line = buf.slice(0, nl);
      buf = buf.slice(nl + (buf.startsWith("\r\n", nl) ? 2 : 1));
      flushLine(line);
    }
  }
  if (buf) flushLine(buf);
  flushLine("");
}
