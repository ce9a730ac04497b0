"use strict";
// The pages' session (defocus_common/web_session.py): the login form, fetch with the CSRF token, a 401 back to
// the login. Every string is shown with textContent, never parsed as HTML.
const session = { csrf: null };
const $ = (id) => document.getElementById(id);

function text(id, value, cls) {
  const el = $(id);
  el.textContent = value;
  if (cls !== undefined) el.className = cls;
}

async function call(method, path, body) {
  const options = { method, headers: {}, credentials: "same-origin" };
  if (session.csrf) options.headers["X-CSRF-Token"] = session.csrf;
  if (body !== undefined) {
    options.headers["Content-Type"] = "application/json";
    options.body = JSON.stringify(body);
  }
  const response = await fetch(path, options);
  let doc = {};
  try { doc = await response.json(); } catch (e) { doc = {}; }
  if (response.status === 401) { showLogin(doc.error || ""); throw new Error(doc.error || "log in"); }
  if (!response.ok) throw new Error(doc.error || response.statusText);
  return doc;
}

// Both pages' job tables: each cell named by its column's heading (data-label), for the cards of a narrow screen
// (session.css).
function labelColumns(tbody) {
  const names = [...tbody.closest("table").querySelectorAll("thead th")].map((th) => th.textContent);
  for (const tr of tbody.rows) [...tr.cells].forEach((td, i) => { if (names[i]) td.dataset.label = names[i]; });
}

// Both pages' result: the side picture (<figure id="result-side-figure">) where the result has one, which is where a
// focus-stepped frame told the sides of the focus apart.
function showSide(files, base) {
  const sided = files.includes("report_side.png");
  $("result-side-figure").hidden = !sided;
  if (sided) $("result-side").src = base + "report_side.png"; else $("result-side").removeAttribute("src");
}

function showLogin(message) {
  session.csrf = null;
  $("console").hidden = true;
  $("login").hidden = false;
  text("login-error", message);
}

// Build the login form in <section id="login">, then call ready() once a session exists (at once on a reload).
function startSession(ready) {
  const section = $("login");
  const heading = document.createElement("h2"); heading.textContent = "Log in";
  const form = document.createElement("form"); form.id = "login-form";
  const label = document.createElement("label"); label.textContent = "Rig token ";
  const input = document.createElement("input");
  Object.assign(input, { id: "token", type: "password", autocomplete: "current-password", required: true, minLength: 16 });
  const submit = document.createElement("button"); submit.type = "submit"; submit.textContent = "Log in";
  const error = document.createElement("p"); error.id = "login-error"; error.className = "error";
  label.append(input); form.append(label, submit); section.replaceChildren(heading, form, error);
  async function resume() {
    try { session.csrf = (await call("GET", "/api/session")).csrf; } catch (e) { return; }
    section.hidden = true;
    $("console").hidden = false;
    ready();
  }
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    try {
      session.csrf = (await call("POST", "/api/login", { token: input.value })).csrf;
      input.value = "";
      resume();
    } catch (e) { text("login-error", e.message, "error"); }
  });
  resume();
}
