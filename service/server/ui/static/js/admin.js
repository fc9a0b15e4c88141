// The admin page: keys, patient links (invites) and the audit log, for the clinic's IT person.
//
// - Sign-in as on the other pages (api.js: the key in this tab's sessionStorage, never in a URL);
//   a key that works but is not an admin's is refused here with a plain message and a way to
//   use another key (the server refuses its calls anyway: 403).
// - A new key's secret comes in the create reply only (POST /api/keys). It is shown in one
//   read-only field with a copy button and a warning, kept in no variable or storage beyond
//   that field, and gone after "Done, hide it" or a reload.
// - Keys: GET /api/keys, DELETE /api/keys/{id}. Links: GET /api/invites (every open session's),
//   DELETE /api/sessions/{sid}/invites/{iid}. Audit: GET /api/audit?limit=&offset= (newest first).
//   Every revocation asks for confirmation in a <dialog>. Every action is audited by the server.
// - All text from the server goes into the page as text (textContent), never as HTML.
// - `window.admin` (for scripts and tests): {ready, role, keys, invites, audit}.

import { Api, forgetKey, signIn } from "./api.js";

const AUDIT_PAGE = 25;
const $ = (id) => document.getElementById(id);

const state = { ready: false, role: null, actor: "", keys: [], invites: [], audit: { total: 0, offset: 0, items: [] } };
window.admin = state;
const api = new Api();

function setStatus(text) { $("page-status").textContent = text; }

function showError(err) {
  const box = $("page-error");
  if (!err) { box.hidden = true; box.textContent = ""; return; }
  if (err.status === 401) {
    box.textContent = "Your key is no longer accepted (revoked, or the server's keys changed). Sign in again.";
    box.hidden = false;
    restart();
    return;
  }
  box.textContent = err.detail ? `The server refused: ${err.detail}` : `Something went wrong: ${err.message || err}`;
  box.hidden = false;
}

/** Run an action, showing any error in the page's banner; resolves to its result or undefined. */
async function guarded(fn) {
  try {
    const out = await fn();
    showError(null);
    return out;
  } catch (err) {
    showError(err);
    return undefined;
  }
}

function when(unix) {
  if (unix === null || unix === undefined) return "";
  const d = new Date(unix * 1000);
  const p = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())} ${p(d.getHours())}:${p(d.getMinutes())}:${p(d.getSeconds())}`;
}

function cell(row, label, text, cls = "") {
  const td = document.createElement("td");
  if (label && text !== "" && text !== null && text !== undefined) td.dataset.label = label;
  if (cls) td.className = cls;
  if (text instanceof Node) td.append(text);
  else td.textContent = text ?? "";
  row.append(td);
  return td;
}

function stateWord(value) {
  const span = document.createElement("span");
  span.className = "state";
  span.dataset.state = value;
  span.textContent = value;
  return span;
}

function emptyRow(body, columns, text) {
  const tr = document.createElement("tr");
  tr.className = "empty";
  const td = cell(tr, "", text);
  td.colSpan = columns;
  body.append(tr);
}

function confirmAction(text, yes) {
  const dialog = $("confirm-dialog");
  $("confirm-text").textContent = text;
  dialog.querySelector("[value=yes]").textContent = yes;
  return new Promise((resolve) => {
    dialog.onclose = () => resolve(dialog.returnValue === "yes");
    dialog.returnValue = "no";
    dialog.showModal();
    dialog.querySelector("[value=no]").focus();
  });
}

function keyName(actor) {
  const m = /^key:([0-9a-f]{12})$/.exec(actor || "");
  const k = m && state.keys.find((x) => x.id === m[1]);
  return k ? `${k.name} (${k.role}, ${k.id})` : actor;
}

// -- keys ------------------------------------------------------------------------------------------

async function loadKeys() {
  state.keys = await api.get("/api/keys");
  const mine = state.keys.find((k) => state.actor === `key:${k.id}`);
  if (mine) $("who").textContent = `Signed in: ${mine.name || mine.id} (admin)`;
  // the name service/__main__.py gives the key it makes at the first start
  $("first-key-note").hidden = !(mine && mine.name.startsWith("first admin (created at first start)"));
  renderKeys();
}

function renderKeys() {
  const body = $("key-rows");
  body.replaceChildren();
  const shown = state.keys.filter((k) => k.active || $("show-revoked").checked);
  for (const k of shown) {
    const tr = document.createElement("tr");
    tr.dataset.key = k.id;
    tr.dataset.state = k.active ? "active" : "revoked";
    tr.dataset.testid = "key-row";
    const name = document.createElement("span");
    name.textContent = k.name || "(unnamed)";
    if (state.actor === `key:${k.id}`) {
      const you = document.createElement("span");
      you.className = "you";
      you.textContent = " (your key)";
      name.append(you);
    }
    cell(tr, "Name", name);
    cell(tr, "Role", k.role);
    cell(tr, "Id", k.id, "mono");
    cell(tr, "Created", when(k.created_at));
    cell(tr, "State", stateWord(k.active ? "active" : "revoked")).title = k.revoked_at ? `revoked ${when(k.revoked_at)}` : "";
    const action = cell(tr, "", "", "action");
    if (k.active) {
      const b = document.createElement("button");
      b.type = "button";
      b.className = "danger";
      b.textContent = "Revoke";
      b.dataset.testid = "revoke-key";
      b.setAttribute("aria-label", `Revoke the key of ${k.name || k.id}`);
      b.onclick = () => revokeKey(k);
      action.append(b);
    }
    body.append(tr);
  }
  if (!shown.length) emptyRow(body, 6, "No keys.");
}

async function revokeKey(k) {
  const self = state.actor === `key:${k.id}`;
  const text = `Revoke the ${k.role} key "${k.name || k.id}" (${k.id})? Whoever holds it is signed out at once` +
    (self ? ". This is the key you are signed in with: this page will ask for another one." : ", and it cannot be used again.");
  if (!(await confirmAction(text, "Revoke the key"))) return;
  await guarded(async () => {
    await api.request("DELETE", `/api/keys/${k.id}`);
    setStatus(`Revoked the key "${k.name || k.id}".`);
    if (self) { restart(); return; }
    await Promise.all([loadKeys(), loadAudit(0)]);
  });
}

async function createKey(ev) {
  ev.preventDefault();
  const name = $("new-name").value.trim();
  const role = $("new-role").value;
  if (!name) { $("new-name").focus(); return; }
  await guarded(async () => {
    const made = await api.post("/api/keys", { name, role });
    $("new-key-name").textContent = `${made.name} (${made.role})`;
    $("new-key-secret").value = made.key;
    $("copy-status").textContent = "";
    $("new-key").hidden = false;
    fitSecret();
    $("new-key-secret").select();
    $("create-form").reset();
    setStatus(`Created a ${made.role} key for "${made.name}". Copy it now: it is shown once.`);
    await Promise.all([loadKeys(), loadAudit(0)]);
  });
}

/** The secret's field as tall as its wrapped text (the whole key readable, also on a phone). */
function fitSecret() {
  const field = $("new-key-secret");
  field.style.height = "auto";
  field.style.height = `${field.scrollHeight + 4}px`;
}

async function copyKey() {
  const field = $("new-key-secret");
  let done = false;
  try {
    await navigator.clipboard.writeText(field.value);
    done = true;
  } catch {
    field.select();
    try { done = document.execCommand("copy"); } catch { done = false; }
  }
  $("copy-status").textContent = done ? "Copied to the clipboard." :
    "Could not copy: select the key and press Ctrl+C (Cmd+C on a Mac).";
}

function hideKey() {
  $("new-key-secret").value = "";
  $("new-key").hidden = true;
  $("copy-status").textContent = "";
}

// -- invites ---------------------------------------------------------------------------------------

async function loadInvites() {
  state.invites = await api.get("/api/invites");
  renderInvites();
}

function renderInvites() {
  const body = $("invite-rows");
  body.replaceChildren();
  const active = state.invites.filter((i) => i.state === "active");
  $("invite-count").textContent = `${active.length} active link${active.length === 1 ? "" : "s"}, ` +
    `${state.invites.length} in all, of sessions in progress.`;
  for (const i of state.invites) {
    const tr = document.createElement("tr");
    tr.dataset.invite = i.invite_id;
    tr.dataset.session = i.session_id;
    tr.dataset.state = i.state;
    tr.dataset.testid = "invite-row";
    cell(tr, "Subject", i.subject);
    cell(tr, "Exercise", i.exercise);
    const link = document.createElement("a");
    link.href = `/sessions?id=${encodeURIComponent(i.session_id)}`;
    link.textContent = `${i.session_id.slice(0, 8)}… (${i.session_state})`;
    cell(tr, "Session", link, "mono");
    cell(tr, "Allows", i.scopes.join(", "));
    cell(tr, "Expires", when(i.expires_at));
    cell(tr, "State", stateWord(i.state));
    const action = cell(tr, "", "", "action");
    if (i.state === "active") {
      const b = document.createElement("button");
      b.type = "button";
      b.className = "danger";
      b.textContent = "Revoke";
      b.dataset.testid = "revoke-invite";
      b.setAttribute("aria-label", `Revoke the link of ${i.subject}`);
      b.onclick = () => revokeInvites([i], `Revoke the link of ${i.subject} (${i.exercise})? The patient's page stops at once.`);
      action.append(b);
      const all = state.invites.filter((x) => x.session_id === i.session_id && x.state === "active");
      if (all.length > 1 && all[0] === i) {
        const s = document.createElement("button");
        s.type = "button";
        s.className = "danger";
        s.textContent = `Revoke all ${all.length}`;
        s.dataset.testid = "revoke-session-invites";
        s.setAttribute("aria-label", `Revoke all ${all.length} links of ${i.subject}'s session`);
        s.onclick = () => revokeInvites(all, `Revoke all ${all.length} links of ${i.subject}'s session?`);
        action.append(" ", s);
      }
    }
    body.append(tr);
  }
  if (!state.invites.length) emptyRow(body, 7, "No patient links for sessions in progress.");
}

async function revokeInvites(list, text) {
  if (!(await confirmAction(text, list.length > 1 ? `Revoke ${list.length} links` : "Revoke the link"))) return;
  await guarded(async () => {
    for (const i of list) {
      await api.request("DELETE", `/api/sessions/${encodeURIComponent(i.session_id)}/invites/${i.invite_id}`);
    }
    setStatus(list.length > 1 ? `Revoked ${list.length} links.` : `Revoked the link of ${list[0].subject}.`);
    await Promise.all([loadInvites(), loadAudit(0)]);
  });
}

// -- audit log -------------------------------------------------------------------------------------

async function loadAudit(offset) {
  const q = new URLSearchParams({ limit: String(AUDIT_PAGE), offset: String(Math.max(0, offset)) });
  const page = await api.get(`/api/audit?${q}`);
  state.audit = { total: page.total, offset: Math.max(0, offset), items: page.items };
  renderAudit();
}

function detailText(detail) {
  if (!detail || typeof detail !== "object") return "";
  return Object.entries(detail).map(([k, v]) => `${k}: ${typeof v === "object" ? JSON.stringify(v) : v}`).join("; ");
}

function renderAudit() {
  const { total, offset, items } = state.audit;
  const body = $("audit-rows");
  body.replaceChildren();
  for (const e of items) {
    const tr = document.createElement("tr");
    tr.dataset.action = e.action;
    tr.dataset.testid = "audit-row";
    cell(tr, "When", when(e.at), "when");
    cell(tr, "Who", keyName(e.actor));
    cell(tr, "What", e.action.replaceAll("_", " "));
    cell(tr, "Session", e.session_id ? `${e.session_id.slice(0, 8)}…` : "", "mono").title = e.session_id || "";
    cell(tr, "Details", detailText(e.detail), "detail");
    body.append(tr);
  }
  if (!items.length) emptyRow(body, 5, "Nothing logged yet.");
  $("audit-count").textContent = total
    ? `Entries ${offset + 1}–${offset + items.length} of ${total}, newest first.` : "The log is empty.";
  $("audit-newer").disabled = offset <= 0;
  $("audit-older").disabled = offset + items.length >= total;
}

// -- start -----------------------------------------------------------------------------------------

function restart() {
  forgetKey();
  api.key = "";
  hideKey();
  start();
}

async function start() {
  state.ready = false;
  document.body.dataset.view = "loading";
  $("main").hidden = true;
  $("refused").hidden = true;
  $("forget-key").hidden = true;
  setStatus("Signing in…");
  const who = await signIn(api, $("key-dialog"));
  state.role = who.role;
  state.actor = who.actor;
  $("forget-key").hidden = !who.auth;
  $("who").textContent = who.auth ? `Signed in: ${who.role} key` : "No keys (development mode: --no-auth)";
  if (who.role !== "admin") {
    document.body.dataset.view = "refused";
    $("refused-text").textContent = `You are signed in with a ${who.role} key. Managing keys, patient links and ` +
      "the audit log needs an admin key: ask whoever runs this service for one.";
    $("refused").hidden = false;
    setStatus("");
    $("other-key").focus();
    return;
  }
  document.body.dataset.view = "admin";
  $("main").hidden = false;
  setStatus("Loading keys, links and the audit log…");
  const ok = await guarded(async () => {
    await loadKeys();  // first: the audit log names keys
    await Promise.all([loadInvites(), loadAudit(0)]);
    return true;
  });
  if (ok) setStatus("");
  state.ready = true;
}

function wire() {
  $("create-form").addEventListener("submit", createKey);
  $("copy-key").onclick = copyKey;
  $("hide-key").onclick = hideKey;
  $("show-revoked").onchange = renderKeys;
  window.addEventListener("resize", () => { if (!$("new-key").hidden) fitSecret(); });
  $("refresh-invites").onclick = () => guarded(loadInvites);
  $("audit-newer").onclick = () => guarded(() => loadAudit(state.audit.offset - AUDIT_PAGE));
  $("audit-older").onclick = () => guarded(() => loadAudit(state.audit.offset + AUDIT_PAGE));
  $("audit-refresh").onclick = () => guarded(() => loadAudit(0));
  $("forget-key").onclick = restart;
  $("other-key").onclick = restart;
}

wire();
start().catch((err) => showError(err));
