// A job's page: its progress, curves from the event stream, log tail, config, stop/resume.
"use strict";

const jobId = window.location.pathname.split("/").pop();
const rows = [];
let job = null;
let stream = null;
let drawPending = false;

const CHARTS = [
  ["chart-success", "eval", "success_rate", { yMin: 0, yMax: 1, color: "#1b8a3a" }],
  ["chart-bc", "train", "bc_loss", { color: "#2a6fdb", empty: "no BC term in this method" }],
  ["chart-filter", "train", "qfilter_fraction", { yMin: 0, yMax: 1, color: "#8a3ab9", empty: "no filter in this method" }],
  ["chart-takeover", "train", "takeover_fraction", { yMin: 0, yMax: 1, color: "#d9822b", empty: "not supervised" }],
  ["chart-violations", "train", "safety_violations_total", { color: "#c0392b", empty: "not supervised" }],
];

function drawCharts() {
  drawPending = false;
  for (const [id, kind, key, options] of CHARTS) {
    const points = rows
      .filter((r) => r.kind === kind && r[key] !== null && r[key] !== undefined)
      .map((r) => [Number(r.env_steps), Number(r[key])]);
    drawChart(document.getElementById(id), points, options);
  }
}

function scheduleDraw() {
  if (!drawPending) {
    drawPending = true;
    window.requestAnimationFrame(drawCharts);
  }
}

function showJob(current) {
  job = current;
  const p = job.progress;
  document.getElementById("job-id").textContent = job.id;
  document.getElementById("title").textContent =
    `${job.spec.task} · ${job.spec.method} · seed ${job.spec.seed} · supervisor ${shepherd.supervisor(job.spec)}`;
  const status = document.getElementById("status");
  status.textContent = job.status;
  status.className = `status status-${job.status}`;
  document.getElementById("reason").textContent = job.reason || "";
  const guides = job.guides || {};
  document.getElementById("guides").textContent =
    `guide imitated: ${guides.imitated || "none"} · takes over: ${guides.fallback || "none (unsupervised)"}`;
  const phase = shepherd.phaseText(job);
  document.getElementById("progress").textContent = (phase ? `${phase} · ` : "") +
    `${p.env_steps} / ${p.total_steps} env steps · ${shepherd.number(p.steps_per_second, 1)} /s` +
    ` · ETA ${job.status === "running" ? shepherd.duration(p.eta_seconds) : "–"}` +
    ` · test success ${shepherd.number(p.success_rate)}` +
    (p.success_rate_unsupervised == null ? "" :
      ` (policy alone ${shepherd.number(p.success_rate_unsupervised)})`) +
    ` · live workers ${p.live_workers}` +
    // On a Ray cluster: where it runs, or that it waits for a node's CPUs.
    (job.node ? ` · node ${job.node}` : "");
  document.getElementById("stop").disabled = !["queued", "running"].includes(job.status);
  document.getElementById("resume").disabled = !["stopped", "failed"].includes(job.status);
}

function openStream() {
  if (stream) stream.close();
  // Last-Event-ID is the browser's business on reconnect; a new stream resends every row,
  // so the rows kept so far are dropped first.
  rows.length = 0;
  stream = new EventSource(`/jobs/${jobId}/events`);
  stream.addEventListener("metrics", (event) => {
    rows.push(JSON.parse(event.data));
    scheduleDraw();
  });
  stream.addEventListener("status", (event) => {
    showJob({ ...job, ...JSON.parse(event.data), spec: job.spec });
  });
  stream.addEventListener("end", () => {
    stream.close();
    stream = null;
    refreshJob();
  });
}

async function refreshJob() {
  try {
    showJob(await shepherd.api(`/jobs/${jobId}`));
  } catch (e) {
    document.getElementById("reason").textContent = e.message;
  }
}

async function refreshLog() {
  try {
    const pre = document.getElementById("log");
    const atEnd = pre.scrollTop + pre.clientHeight >= pre.scrollHeight - 4;
    pre.textContent = await shepherd.api(`/jobs/${jobId}/log?tail_bytes=16384`);
    if (atEnd) pre.scrollTop = pre.scrollHeight;
  } catch (e) {
    document.getElementById("log").textContent = e.message;
  }
}

async function refreshWorkers() {
  try {
    const all = (await shepherd.api("/workers")).workers.filter((w) => w.job_id === jobId);
    const body = document.querySelector("#workers tbody");
    body.replaceChildren(...all.map((w) => {
      const row = document.createElement("tr");
      row.dataset.kind = w.kind;
      shepherd.cell(row, w.kind);
      shepherd.cell(row, w.worker_id || "–");
      shepherd.cell(row, w.live ? "yes" : "no");
      shepherd.cell(row, w.episodes === null ? "–" : String(w.episodes), "num");
      shepherd.cell(row, w.pid === null ? "remote" : String(w.pid), "num");
      shepherd.cell(row, w.lost || "");
      return row;
    }));
    document.getElementById("no-workers").hidden = all.length > 0;
  } catch (e) {
    document.getElementById("no-workers").textContent = e.message;
  }
}

async function act(verb) {
  const error = document.getElementById("action-error");
  error.textContent = "";
  try {
    showJob(await shepherd.post(`/jobs/${jobId}/${verb}`));
    if (verb === "resume") openStream();
    refreshWorkers();
  } catch (e) {
    error.textContent = e.message;
  }
}

// Whether the job's page shows the RoA slice: a supervised run with the model-based
// estimate (a task with a model).
function hasRoa() {
  const supervisor = job.spec.supervisor || {};
  return Boolean(supervisor.enabled && supervisor.estimator === "model");
}

let roaDrawn = false;

// The RoA slice, read as data: the page's policy admits no blob: images, and a fetch shows
// the reason when there is no picture. Asked for only once the run has a checkpoint (the
// service answers 409 before, which the browser would log as an error).
async function showRoa() {
  if (!hasRoa()) return;
  document.getElementById("roa").hidden = false;
  const status = document.getElementById("roa-status");
  const img = document.getElementById("roa-slice");
  const redraw = document.getElementById("roa-redraw");
  if (!job.has_checkpoint) {
    status.textContent = "no checkpoint yet: the slice is drawn once there is one";
    redraw.disabled = true;
    return;
  }
  roaDrawn = true;
  redraw.disabled = true;
  status.textContent = "drawing the slice …";
  try {
    const response = await fetch(`/jobs/${jobId}/roa.png`, { credentials: "same-origin" });
    if (!response.ok) {
      const body = await response.json().catch(() => ({}));
      throw new Error(body.detail || `HTTP ${response.status}`);
    }
    const data = await new Promise((resolve, reject) => {
      const reader = new FileReader();
      reader.onload = () => resolve(reader.result);
      reader.onerror = () => reject(reader.error);
      response.blob().then((blob) => reader.readAsDataURL(blob), reject);
    });
    img.src = data;
    img.hidden = false;
    status.textContent = "";
  } catch (e) {
    status.textContent = `No RoA slice: ${e.message}`;
  } finally {
    redraw.disabled = false;
  }
}

// The last checkpoint's policy on test pair 0, rendered by the service on demand (seconds).
async function showVideo() {
  const note = document.getElementById("video-note");
  if (!job.has_checkpoint) {
    note.textContent = "no checkpoint yet: the film is of the last checkpoint";
    return;
  }
  note.textContent = "rendering…";
  try {
    const response = await fetch(`/jobs/${jobId}/video`, { credentials: "same-origin" });
    if (!response.ok) throw new Error((await response.json()).detail || `HTTP ${response.status}`);
    const reader = new FileReader();  // a data: URL, which the page's policy lets images load
    reader.onload = () => {
      const img = document.getElementById("video");
      img.src = reader.result;
      img.hidden = false;
      note.textContent = "the last checkpoint, without exploration noise; orange frames: the guide acted";
    };
    reader.readAsDataURL(await response.blob());
  } catch (e) {
    note.textContent = e.message;
  }
}

async function start() {
  document.getElementById("stop").addEventListener("click", () => act("stop"));
  document.getElementById("resume").addEventListener("click", () => act("resume"));
  document.getElementById("video-show").addEventListener("click", showVideo);
  await refreshJob();
  if (!job) return;
  document.getElementById("config").textContent = JSON.stringify(job.spec, null, 2);
  drawCharts();
  document.getElementById("roa-redraw").addEventListener("click", showRoa);
  showRoa();
  openStream();
  refreshLog();
  refreshWorkers();
  setInterval(() => {
    if (job && !["succeeded", "failed", "stopped"].includes(job.status)) {
      refreshJob().then(() => {
        if (!roaDrawn && job.has_checkpoint) showRoa();
      });
      refreshLog();
      refreshWorkers();
    }
  }, 2000);
}

start();
