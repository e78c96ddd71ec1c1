// DOM helpers. Every text goes in through textContent (never innerHTML), so nothing the
// service or a file sends can become markup or script.

/** h("tag.class#id", {attr: value, onclick: fn}, ...children) */
export function h(spec, attrs = {}, ...children) {
  const m = /^([a-z0-9]+)((?:[.#][\w-]+)*)$/i.exec(spec);
  const el = document.createElement(m ? m[1] : spec);
  if (m && m[2]) {
    for (const part of m[2].match(/[.#][\w-]+/g)) {
      if (part[0] === ".") el.classList.add(part.slice(1));
      else el.id = part.slice(1);
    }
  }
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith("on") && typeof v === "function") el.addEventListener(k.slice(2), v);
    else if (k === "testid") el.setAttribute("data-testid", v);
    else if (v === true) el.setAttribute(k, "");
    else el.setAttribute(k, String(v));
  }
  append(el, children);
  return el;
}

function append(el, children) {
  for (const c of children.flat(Infinity)) {
    if (c === undefined || c === null || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
}

/** Replaces the children of `el`. */
export function fill(el, ...children) {
  el.replaceChildren();
  append(el, children);
  return el;
}

/** A number for a table: fixed significant digits, no exponent for ordinary sizes. */
export function num(v, digits = 4) {
  if (v === null || v === undefined) return "–";
  if (typeof v !== "number" || !Number.isFinite(v)) return String(v);
  if (v === 0) return "0";
  const a = Math.abs(v);
  if (a >= 1e6 || a < 1e-3) return v.toExponential(digits - 1);
  return Number(v.toPrecision(digits)).toString();
}

/** "3 min ago" for an RFC 3339 time. */
export function age(iso, now = Date.now()) {
  const t = Date.parse(iso);
  if (!Number.isFinite(t)) return "–";
  const s = Math.max(0, Math.round((now - t) / 1000));
  if (s < 60) return `${s} s ago`;
  if (s < 3600) return `${Math.round(s / 60)} min ago`;
  if (s < 86400) return `${Math.round(s / 3600)} h ago`;
  return `${Math.round(s / 86400)} d ago`;
}

/** A labelled form control: <label for=id>text</label><control id=id>. */
export function field(text, control, hint) {
  const id = control.id || (control.id = "f-" + Math.random().toString(36).slice(2, 9));
  const parts = [h("label", { for: id }, text), control];
  if (hint) {
    const hid = id + "-hint";
    control.setAttribute("aria-describedby", hid);
    parts.push(h("small.hint", { id: hid }, hint));
  }
  return h("div.field", {}, parts);
}

/** Saves `blob` as `name` through a temporary object URL. */
export function saveBlob(blob, name) {
  const url = URL.createObjectURL(blob);
  const a = h("a", { href: url, download: name, hidden: true });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

/** The problem's grid: {x, y|null, nx, ny, dims}. */
export function gridOf(problem) {
  const x = problem.grid.x, y = problem.grid.y || null;
  return { x, y, nx: x.length, ny: y ? y.length : 1, dims: y ? 3 : 2 };
}

/** Heights of a problem field as a flat array in grid order (x fastest), or null. */
export function flatHeights(v, n) {
  if (v === undefined || v === null) return null;
  const flat = Array.isArray(v[0]) ? v.flat() : v;
  return flat.length === n ? flat : null;
}

/** Flat grid-order values as rows z[iy][ix]. */
export function rows(flat, nx, ny) {
  const out = [];
  for (let j = 0; j < ny; j++) out.push(flat.slice(j * nx, (j + 1) * nx));
  return out;
}
