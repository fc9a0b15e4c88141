// REST and WebSocket access for the pages: the user's API key, tickets, a patient's invite.
//
// - A key is kept in sessionStorage (this tab only), or in localStorage when the user ticks
//   "remember on this device" (a kiosk set up once by staff). It is sent as a Bearer header.
// - A browser cannot set headers on a WebSocket: `wsUrl(path)` gets a single-use ticket for
//   that path (POST /api/tickets), or uses the page's `?invite=` token (a patient's link).
// - Errors are `ApiError` with the HTTP status and the server's `detail` text.

const KEY = "jointangles.key";

export class ApiError extends Error {
  constructor(status, detail) {
    super(`${status}: ${detail}`);
    this.status = status;
    this.detail = detail;
  }
}

export function storedKey() {
  return sessionStorage.getItem(KEY) || localStorage.getItem(KEY) || "";
}

export function storeKey(key, remember) {
  forgetKey();
  (remember ? localStorage : sessionStorage).setItem(KEY, key);
}

export function forgetKey() {
  sessionStorage.removeItem(KEY);
  localStorage.removeItem(KEY);
}

/** An ApiError with the server's `detail` text (FastAPI's error body) when it sent one. */
async function errorOf(res) {
  let detail = res.statusText;
  try {
    const doc = await res.json();
    detail = typeof doc.detail === "string" ? doc.detail : JSON.stringify(doc.detail);
  } catch { /* not JSON */ }
  return new ApiError(res.status, detail);
}

export class Api {
  /** @param {{key?: string, invite?: string}} opts */
  constructor({ key = storedKey(), invite = "" } = {}) {
    this.key = key;
    this.invite = invite;
  }

  headers(extra = {}) {
    // A custom header: another site cannot send it without a CORS preflight (never granted), so
    // without keys (--no-auth) the server takes it as "from our own pages" (service/server/guards.py).
    const h = { "X-Jointangles-Client": "pages", ...extra };
    if (this.key) h.Authorization = `Bearer ${this.key}`;
    return h;
  }

  async request(method, path, body) {
    const init = { method, headers: this.headers(body === undefined ? {} : { "Content-Type": "application/json" }) };
    if (body !== undefined) init.body = JSON.stringify(body);
    const res = await fetch(path, init);
    if (!res.ok) throw await errorOf(res);
    if (res.status === 204) return null;
    const type = res.headers.get("content-type") || "";
    return type.includes("json") ? res.json() : res.text();
  }

  get(path) { return this.request("GET", path); }
  post(path, body = {}) { return this.request("POST", path, body); }

  /** The caller's role, or null when a key is needed (401). */
  async whoami() {
    try {
      return await this.get("/api/whoami");
    } catch (err) {
      if (err.status === 401 || err.status === 403) return null;
      throw err;
    }
  }

  /** A ws:// URL for `path` carrying a fresh ticket (or the invite) and `params`. */
  async wsUrl(path, params = {}) {
    const q = new URLSearchParams(params);
    if (this.invite) q.set("invite", this.invite);
    else {
      const { ticket } = await this.post("/api/tickets", { path });
      q.set("ticket", ticket);
    }
    const scheme = location.protocol === "https:" ? "wss:" : "ws:";
    return `${scheme}//${location.host}${path}?${q}`;
  }

  /** A same-origin URL for an <img> or a download that cannot send headers (ticketed). */
  async ticketedUrl(path, params = {}) {
    const q = new URLSearchParams(params);
    const { ticket } = await this.post("/api/tickets", { path });
    q.set("ticket", ticket);
    return `${path}?${q}`;
  }

  /** Download a text export with the key header (no key in the URL), saved as `filename`. */
  async download(path, filename) {
    const res = await fetch(path, { headers: this.headers() });
    if (!res.ok) throw await errorOf(res);
    const blob = await res.blob();
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob);
    a.download = filename;
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 10_000);
  }
}

/**
 * Make sure the page can call the API: returns the role, asking for a key in `dialog`
 * (a <dialog> with a form holding #key-input and #key-remember) until one works.
 */
export async function signIn(api, dialog) {
  let who = await api.whoami();
  while (!who) {
    const key = await askKey(dialog);
    api.key = key.value;
    who = await api.whoami();
    if (who) storeKey(key.value, key.remember);
    else dialog.querySelector(".key-error").textContent = "That key was not accepted. Try again.";
  }
  dialog.querySelector(".key-error").textContent = "";
  return who;
}

function askKey(dialog) {
  return new Promise((resolve) => {
    const form = dialog.querySelector("form");
    const input = dialog.querySelector("#key-input");
    form.onsubmit = (ev) => {
      ev.preventDefault();
      dialog.close();
      resolve({ value: input.value.trim(), remember: dialog.querySelector("#key-remember")?.checked });
    };
    dialog.showModal();
    input.focus();
  });
}
