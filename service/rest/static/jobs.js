// The jobs table, following the service's event stream (GET /events): each job's row is
// redrawn when the job changes, no reload, no polling. Only while the stream cannot be
// opened does the table read GET /jobs, slowly, and try the stream again after each read.
"use strict";

const LIMIT = 200;
const SLOW_POLL_MS = 15000;

function jobRow(job) {
  const p = job.progress;
  const row = document.createElement("tr");
  row.dataset.job = job.id;
  pickCell(row, job.id);
  const id = shepherd.cell(row, "");
  const link = document.createElement("a");
  link.href = `/job/${job.id}`;
  link.textContent = job.id;
  id.appendChild(link);
  const status = shepherd.cell(row, "");
  const badge = document.createElement("span");
  badge.className = `status status-${job.status}`;
  badge.textContent = job.status;
  status.appendChild(badge);
  shepherd.cell(row, job.spec.task);
  shepherd.cell(row, job.spec.method);
  shepherd.cell(row, String(job.spec.seed), "num");
  shepherd.cell(row, shepherd.supervisor(job.spec));
  const steps = shepherd.cell(row, `${p.env_steps} / ${p.total_steps}`, "num env-steps");
  steps.dataset.steps = String(p.env_steps);
  const phase = shepherd.phaseText(job);
  if (phase) {
    const line = document.createElement("div");
    line.className = "phase muted";
    line.textContent = phase;
    steps.appendChild(line);
  }
  shepherd.cell(row, shepherd.number(p.steps_per_second, 1), "num");
  shepherd.cell(row, job.status === "running" ? shepherd.duration(p.eta_seconds) : "–", "num");
  shepherd.cell(row, shepherd.number(p.success_rate), "num");
  shepherd.cell(row, shepherd.number(p.qfilter_fraction), "num");
  shepherd.cell(row, shepherd.number(p.takeover_fraction), "num");
  shepherd.cell(row, p.safety_violations_total === null ? "–" : String(p.safety_violations_total), "num");
  shepherd.cell(row, String(p.live_workers), "num");
  return row;
}

// Jobs picked for the compare view: kept across the table's redraws.
const picked = new Set();

function pickCell(row, jobId) {
  const box = document.createElement("input");
  box.type = "checkbox";
  box.className = "pick";
  box.checked = picked.has(jobId);
  box.title = "pick for the compare view";
  box.addEventListener("change", () => {
    if (box.checked) picked.add(jobId);
    else picked.delete(jobId);
    showPicked();
  });
  shepherd.cell(row, "", "pick").appendChild(box);
}

function showPicked() {
  const link = document.getElementById("compare-link");
  link.href = picked.size ? `/compare?jobs=${[...picked].join(",")}` : "/compare";
  link.textContent = picked.size ? `Compare the ${picked.size} jobs picked` : "Compare runs";
}

document.getElementById("pick-all").addEventListener("change", (event) => {
  for (const box of document.querySelectorAll("#jobs tbody input.pick")) {
    box.checked = event.target.checked;
    const jobId = box.closest("tr").dataset.job;
    if (box.checked) picked.add(jobId);
    else picked.delete(jobId);
  }
  showPicked();
});

// The rows shown, by job id, and the ids in the table's order (newest first).
const rowsById = new Map();
let order = [];
let total = 0;
let stream = null;

function updated() {
  document.getElementById("updated").textContent = `updated ${new Date().toLocaleTimeString()}`;
  document.getElementById("error").textContent = "";
}

// The jobs listed and their number: rows of jobs no longer listed go, the rest are put in order.
function showListed(ids, count) {
  order = ids;
  total = count;
  for (const id of [...rowsById.keys()]) if (!ids.includes(id)) rowsById.delete(id);
  const body = document.querySelector("#jobs tbody");
  body.replaceChildren(...ids.filter((id) => rowsById.has(id)).map((id) => rowsById.get(id)));
  document.getElementById("job-count").textContent = `(${total})`;
  document.getElementById("no-jobs").hidden = total > 0;
}

// One job changed: its row is drawn again, in its place.
function showJob(job) {
  const row = jobRow(job);
  const shown = rowsById.get(job.id);
  rowsById.set(job.id, row);
  if (shown && shown.isConnected) shown.replaceWith(row);
  else if (order.includes(job.id)) showListed(order, total);
}

function openStream() {
  if (stream) stream.close();
  // The browser sends Last-Event-ID itself when it reconnects, and is then sent only the
  // jobs that changed meanwhile.
  stream = new EventSource(`/events?limit=${LIMIT}`);
  stream.addEventListener("jobs", (event) => {
    const listed = JSON.parse(event.data);
    showListed(listed.ids, listed.total);
    updated();
  });
  stream.addEventListener("job", (event) => {
    showJob(JSON.parse(event.data));
    updated();
  });
  stream.addEventListener("error", () => {
    if (stream.readyState !== EventSource.CLOSED) return;  // the browser reconnects
    stream = null;
    document.getElementById("error").textContent = "The event stream stopped; reading the jobs every 15 s.";
    window.setTimeout(slowPoll, SLOW_POLL_MS);
  });
}

// The fallback: one read of GET /jobs, then the stream tried again.
async function slowPoll() {
  try {
    const page = await shepherd.api(`/jobs?limit=${LIMIT}`);
    for (const job of page.items) rowsById.set(job.id, jobRow(job));
    showListed(page.items.map((job) => job.id), page.total);
    updated();
  } catch (e) {
    document.getElementById("error").textContent = `Cannot read the jobs: ${e.message}`;
  }
  openStream();
}

openStream();
