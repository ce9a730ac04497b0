"use strict";
// The field page (session.js logs in and calls): every string from the rig is shown with textContent.
function list(id, items) {
  const ul = $(id);
  ul.replaceChildren(...items.map((item) => { const li = document.createElement("li"); li.textContent = item; return li; }));
}

function render(state) {
  text("rig", state.rig + (state.simulated ? " (simulated rig)" : ""));
  definitions("devices", Object.entries(state.devices));
  const b = state.bracket;
  text("bracket", `bracket f/${b.f_numbers.join(", f/")} at ISO ${b.iso}, ${b.base_exposure_s} s at f/${b.f_numbers[0]}; ` +
    `${b.lens_mm} mm focused at ${b.focus_m} m; focus step (rig.toml) ${b.focus_step}`);
  if (!stepChosen) { $("focus-step").value = b.focus_step; stepChosen = true; }  // the rig's, until the user picks
  const a = state.activity;
  $("capture").disabled = $("upload").disabled = Boolean(a.running);
  text("activity", a.running ? `${a.running}: ${a.stage} ${a.done}/${a.total}` : "idle");
  $("progress").hidden = !a.running;
  if (a.running && a.total) { $("progress").max = a.total; $("progress").value = a.done; }
  showOutcome(a.last);
  showCapture(state.last_capture);
  const s = state.spool;
  text("spool", `${s.dir}: ${s.pending.length} pending, ${s.done.length} uploaded, ${s.partial.length} interrupted, ` +
    `${(s.free_bytes / 2 ** 30).toFixed(1)} GiB free`);
  list("pending", s.pending);
  const server = state.server;
  if (server.reachable === false) text("server", `depth server away: ${server.detail} (retry with Upload now)`, "away");
  else if (server.reachable) text("server", `depth server: ${server.detail}`, "ok");
  else text("server", "depth server: not asked yet", "");
}

let shownCapture = null, stepChosen = false;
function showOutcome(last) {
  if (!last || !last.what) { text("outcome", ""); return; }
  if (!last.ok) { text("outcome", `${last.what} failed: ${last.error}${last.kept ? "; " + last.kept : ""}`, "error"); return; }
  if (last.what === "upload") {
    const skipped = (last.skipped || []).map((k) => `; ${k.scene} skipped (${k.reason})`).join("");
    text("outcome", `uploaded ${last.uploaded.length} scene(s)` + last.uploaded.map((u) => ` ${u.scene} → ${u.scene_id}`).join(",") +
      skipped, skipped ? "error" : "ok");
    return;
  }
  text("outcome", `captured ${last.scene_id} in ${last.seconds.toFixed(1)} s` +
    (last.warnings.length ? "; " + last.warnings.join("; ") : ""), last.warnings.length ? "error" : "ok");
}

function showCapture(last) {
  if (!last || !last.scene_id || shownCapture === last.scene_id) return;
  shownCapture = last.scene_id;
  $("thumbs").replaceChildren(...last.frames.map((kind) => {
    const figure = document.createElement("figure");
    const img = document.createElement("img");
    img.className = "thumb";
    img.alt = kind;
    img.src = `/thumb/${encodeURIComponent(last.scene_id)}/${encodeURIComponent(kind)}`;
    const caption = document.createElement("figcaption");
    caption.textContent = kind === "depth" ? "RealSense depth"
      : kind.startsWith("focus-step-") ? `${kind.slice(11)} after the focus step` : kind;
    figure.append(img, caption);
    return figure;
  }));
}

function definitions(id, entries) {
  $(id).replaceChildren(...entries.flatMap(([name, value]) => {
    const dt = document.createElement("dt"); dt.textContent = name;
    const dd = document.createElement("dd"); dd.textContent = value;
    return [dt, dd];
  }));
}

async function cameraDetails() {
  try {
    const doc = await call("GET", "/api/camera");
    definitions("camera", doc.ok ? Object.entries(doc.details) : [["camera", `not connected: ${doc.error}`]]);
  } catch (e) { definitions("camera", [["camera", e.message]]); }
}

async function refresh() {
  try { render(await call("GET", "/api/state")); } catch (e) { /* shown by call */ }
}

async function refreshJobs() {
  text("jobs-status", "asking the depth server …", "");
  try {
    const doc = await call("GET", "/api/jobs");
    if (!doc.reachable) {  // asked again every 10 s until it answers
      text("jobs-status", `depth server away: ${doc.error}; asking again in 10 s`, "away");
      setTimeout(refreshJobs, 10000);
      return;
    }
    text("jobs-status", `${doc.jobs.length} job(s)`, "ok");
    $("jobs").replaceChildren(...doc.jobs.map((j) => {
      const tr = document.createElement("tr");
      for (const value of [j.job_id, j.scene_id, j.state + (j.error ? ": " + j.error : ""), progressOf(j)]) {
        const td = document.createElement("td"); td.textContent = value; tr.append(td);
      }
      const cell = document.createElement("td");
      if (j.state === "finished") {
        const button = document.createElement("button");
        button.type = "button"; button.className = "show-result"; button.textContent = "depth";
        button.addEventListener("click", () => showResult(j.job_id));
        cell.append(button);
      }
      tr.append(cell);
      return tr;
    }));
    labelColumns($("jobs"));
    if (doc.jobs.some((j) => j.state === "queued" || j.state === "running")) setTimeout(refreshJobs, 2000);
    refresh();
  } catch (e) { text("jobs-status", e.message, "error"); }
}

const seen = {};  // job id → [first time, first step] of its running stage: the ETA's rate
function progressOf(j) {
  if (j.state === "queued") return j.queue_position ? `queued #${j.queue_position}` : "queued";
  if (j.state !== "running" || !j.steps) return "";
  const now = Date.now() / 1000, key = j.job_id + j.stage;
  if (!seen[key]) seen[key] = [now, j.step];
  const [t0, s0] = seen[key];
  let eta = "";
  if (j.step > s0 && now > t0) eta = `, about ${Math.ceil((j.steps - j.step) * (now - t0) / (j.step - s0))} s left`;
  return `${j.stage} ${j.step}/${j.steps}${eta}`;
}

async function showResult(jobId) {
  text("jobs-status", `fetching the result of ${jobId} …`, "");
  try {
    const doc = await call("POST", `/api/results/${encodeURIComponent(jobId)}`);
    if (!doc.ok) { text("jobs-status", doc.error, "error"); return; }
    const base = `/results/${encodeURIComponent(jobId)}/`;
    text("result-title", `job ${jobId}`);
    $("result-depth").src = base + "depth.png";
    showSide(doc.files, base);
    const lines = doc.lines;  // the summary in words, as the CLIs say it (ResultSummary.lines)
    list("result-lines", lines);
    $("result-report").href = base + "report.html";
    $("result").hidden = false;
    text("jobs-status", `result of ${jobId}`, "ok");
  } catch (e) { text("jobs-status", e.message, "error"); }
}

const started = {};  // stage → [time, done] of its first event: an upload's rate
function rate(event) {
  if (!event.stage.startsWith("upload")) return "";
  const now = Date.now() / 1000;
  if (!started[event.stage]) started[event.stage] = [now, event.done];
  const [t0, d0] = started[event.stage];
  return now > t0 ? ` bytes, ${((event.done - d0) / (now - t0) / 1e6).toFixed(1)} MB/s` : " bytes";
}

function listen() {
  const events = new EventSource("/api/events");
  events.onmessage = (message) => {
    const event = JSON.parse(message.data);
    if (event.kind === "progress") {
      text("activity", `${event.stage} ${event.done}/${event.total}${rate(event)}`);
      $("progress").hidden = false; $("progress").max = event.total || 1; $("progress").value = event.done;
    } else refresh();
  };
}

function ready() {
  refresh();
  listen();
  refreshJobs();
  setInterval(refresh, 5000);
}

window.addEventListener("DOMContentLoaded", () => {
  $("focus-step").addEventListener("change", () => { stepChosen = true; });
  $("capture-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    try { await call("POST", "/api/capture", { scene: $("scene").value, focus_step: $("focus-step").value }); refresh(); }
    catch (e) { text("outcome", e.message, "error"); }
  });
  $("upload").addEventListener("click", async () => {
    try { await call("POST", "/api/upload"); refresh(); } catch (e) { text("outcome", e.message, "error"); }
  });
  $("refresh-jobs").addEventListener("click", refreshJobs);
  $("camera-details").addEventListener("click", cameraDetails);
  $("solve").addEventListener("click", async () => {
    try {
      const doc = await call("POST", "/api/solve");
      if (!doc.ok) { text("jobs-status", doc.error, "error"); return; }
      const said = doc.new ? "submitted" : "is already queued or running";
      text("jobs-status", `job ${doc.job_id} ${said} for ${doc.scene_id}`, "ok");
      refreshJobs();
    } catch (e) { text("jobs-status", e.message, "error"); }
  });
  startSession(ready);
});
