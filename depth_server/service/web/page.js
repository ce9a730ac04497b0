"use strict";
// The results page (session.js logs in and calls): every string from the server is shown with textContent.
function cell(tr, value) { const td = document.createElement("td"); td.textContent = value; tr.append(td); return td; }

function button(label, cls, action) {
  const b = document.createElement("button"); b.type = "button"; b.className = cls; b.textContent = label;
  b.addEventListener("click", action); return b;
}

async function refresh() {
  try {
    const doc = await call("GET", "/api/jobs");
    text("rig", `rig ${doc.rig}`);
    text("status", `${doc.jobs.length} job(s)`, "ok");
    $("jobs").replaceChildren(...doc.jobs.map((j) => {
      const tr = document.createElement("tr");
      cell(tr, j.job_id); cell(tr, j.scene_id); cell(tr, j.state + (j.error ? ": " + j.error : ""));
      cell(tr, j.state === "running" && j.steps ? `${j.stage} ${j.step}/${j.steps}` : "");
      const result = cell(tr, "");
      if (j.state === "finished") result.append(button("depth", "show-result", () => showResult(j)));
      const actions = cell(tr, "");
      if (j.state === "queued" || j.state === "running") actions.append(button("cancel", "cancel", () => cancel(j.job_id)));
      return tr;
    }));
    labelColumns($("jobs"));
    const scenes = await call("GET", "/api/scenes");
    $("scenes").replaceChildren(...scenes.scenes.map((name) => { const li = document.createElement("li"); li.textContent = name; return li; }));
    if (doc.jobs.some((j) => j.state === "queued" || j.state === "running")) setTimeout(refresh, 2000);
  } catch (e) { text("status", e.message, "error"); }
}

async function cancel(jobId) {
  try { await call("POST", `/api/jobs/${encodeURIComponent(jobId)}/cancel`); refresh(); }
  catch (e) { text("status", e.message, "error"); }
}

async function showResult(job) {
  try {
    const doc = await call("GET", `/api/jobs/${encodeURIComponent(job.job_id)}/summary`);
    const base = `/results/${encodeURIComponent(job.job_id)}/`;
    text("result-title", `job ${job.job_id} (scene ${job.scene_id})`);
    $("result-depth").src = base + "depth.png";
    showSide(job.files, base);
    const lines = doc.lines;  // the summary in words, as the CLIs say it (ResultSummary.lines)
    $("result-lines").replaceChildren(...lines.map((line) => { const li = document.createElement("li"); li.textContent = line; return li; }));
    $("result-report").href = base + "report.html";
    $("result-files").replaceChildren(...job.files.map((name) => {
      const li = document.createElement("li"); const a = document.createElement("a");
      a.href = base + encodeURIComponent(name); a.textContent = name; li.append(a); return li;
    }));
    $("result").hidden = false;
  } catch (e) { text("status", e.message, "error"); }
}

window.addEventListener("DOMContentLoaded", () => startSession(refresh));
