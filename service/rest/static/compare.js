// The compare view: the curves of the jobs picked (?jobs=ID,ID) or of a task (?task=ID),
// the seeds of a group as mean +- 1 std (GET /compare/curves aggregates them), or one by
// one; the CSV link downloads the same numbers (GET /compare/curves.csv).
"use strict";

const COLORS = ["#2a6fdb", "#d9822b", "#1b8a3a", "#8a3ab9", "#c0392b", "#17a2b8", "#7f6a00", "#e83e8c"];
const DASHES = [null, "6 3", "2 2", "9 3 2 3", "4 4"];
const REFRESH_MS = 5000;
const COMPARE_CHARTS = {
  success_rate: { yMin: 0, yMax: 1 },
  qfilter_fraction: { yMin: 0, yMax: 1, empty: "no filter in these methods" },
  takeover_fraction: { yMin: 0, yMax: 1, empty: "not supervised" },
  safety_violations_total: { empty: "not supervised" },
  bc_loss: { empty: "no BC term in these methods" },
};

const chosen = new URLSearchParams(window.location.search);
let comparison = null;

function selection() {
  const q = new URLSearchParams();
  if (chosen.get("task")) q.set("task", chosen.get("task"));
  else if (chosen.get("jobs")) q.set("jobs", chosen.get("jobs"));
  return q;
}

function showEach() {
  return document.getElementById("each").checked;
}

function groupSeries(metric) {
  return comparison.groups.map((group, i) => {
    const c = group.curves[metric];
    const several = c.n.some((n) => n > 1);
    return {
      label: `${group.label} (${group.jobs.length} seed${group.jobs.length === 1 ? "" : "s"})`,
      color: COLORS[i % COLORS.length],
      points: c.env_steps.map((x, k) => [x, c.mean[k]]),
      band: several ? c.env_steps.map((x, k) => [x, c.mean[k] - c.std[k], c.mean[k] + c.std[k]]) : null,
    };
  });
}

function jobSeries(metric) {
  const colorOf = new Map(comparison.groups.map((g, i) => [g.label, COLORS[i % COLORS.length]]));
  const seen = new Map();
  return comparison.jobs.map((job) => {
    const k = seen.get(job.group) || 0;
    seen.set(job.group, k + 1);
    const c = job.curves[metric];
    return {
      label: `${job.group} · seed ${job.seed} (${job.id})`,
      color: colorOf.get(job.group),
      dash: DASHES[k % DASHES.length],
      points: c.env_steps.map((x, i) => [x, c.values[i]]),
    };
  });
}

function draw() {
  const each = showEach();
  let legend = [];
  for (const [metric, options] of Object.entries(COMPARE_CHARTS)) {
    const series = each ? jobSeries(metric) : groupSeries(metric);
    drawSeries(document.getElementById(`compare-${metric}`), series, options);
    if (metric === "success_rate") legend = series;
  }
  drawLegend(document.getElementById("legend"), legend.map((s) => ({
    label: s.label, color: s.color, dash: s.dash, band: Boolean(s.band),
  })));
  document.getElementById("aggregation").textContent = each
    ? "· each seed"
    : "· mean ± 1 std over the seeds of a group (shaded)";
  const csv = selection();
  csv.set("seeds", each ? "each" : "mean");
  document.getElementById("csv").href = `/compare/curves.csv?${csv}`;
}

function showGroups() {
  const body = document.querySelector("#groups tbody");
  body.replaceChildren(...comparison.groups.map((group) => {
    const row = document.createElement("tr");
    shepherd.cell(row, group.label);
    shepherd.cell(row, String(group.jobs.length), "num");
    const cell = shepherd.cell(row, "");
    for (const id of group.jobs) {
      const link = document.createElement("a");
      link.href = `/job/${id}`;
      link.textContent = id;
      cell.append(link, " ");
    }
    return row;
  }));
}

async function load() {
  const error = document.getElementById("error");
  try {
    comparison = await shepherd.api(`/compare/curves?${selection()}`);
    error.textContent = "";
  } catch (e) {
    error.textContent = `Cannot compare: ${e.message}`;
    return false;
  }
  draw();
  showGroups();
  document.body.dataset.loaded = String(Number(document.body.dataset.loaded || 0) + 1);
  return comparison.jobs.some((j) => ["queued", "running", "stopping"].includes(j.status));
}

async function fillTasks() {
  const select = document.getElementById("task");
  try {
    const page = await shepherd.api("/jobs?limit=200");
    const tasks = [...new Set(page.items.map((j) => j.spec.task))].sort();
    for (const task of tasks) {
      const option = document.createElement("option");
      option.value = option.textContent = task;
      select.appendChild(option);
    }
  } catch (e) {
    document.getElementById("error").textContent = e.message;
  }
  select.value = chosen.get("task") || "";
  select.addEventListener("change", () => {
    const q = new URLSearchParams();
    if (select.value) q.set("task", select.value);
    else if (chosen.get("jobs")) q.set("jobs", chosen.get("jobs"));
    window.location.assign(`/compare${q.size ? `?${q}` : ""}`);
  });
}

async function start() {
  document.getElementById("each").addEventListener("change", () => comparison && draw());
  await fillTasks();
  if (!selection().size) {
    document.getElementById("hint").hidden = false;
    document.getElementById("csv").hidden = true;
    return;
  }
  if (await load()) {
    const timer = setInterval(async () => {
      if (!(await load())) clearInterval(timer);
    }, REFRESH_MS);
  }
}

start();
