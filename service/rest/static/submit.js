// The submit form: a job spec POSTed to /jobs as it is; the API validates it, and each
// part of its error ("field: message; ...") is shown beside the field it names.
"use strict";

const FIELDS = ["task", "method", "steps", "seed", "guidance.guide", "workers"];
const NUMBERS = new Set(["steps", "seed", "workers"]);

function setPath(spec, dotted, value) {
  const parts = dotted.split(".");
  let node = spec;
  for (const part of parts.slice(0, -1)) node = node[part] = node[part] || {};
  node[parts[parts.length - 1]] = value;
}

function typed(text) {
  try {
    return JSON.parse(text);
  } catch {
    return text;
  }
}

function specOf(form) {
  const data = new FormData(form);
  const spec = {};
  for (const name of FIELDS) {
    const text = String(data.get(name) || "").trim();
    if (text !== "") setPath(spec, name, NUMBERS.has(name) ? Number(text) : text);
  }
  const estimator = data.get("supervisor.estimator");
  if (estimator) setPath(spec, "supervisor", { enabled: true, estimator });
  for (const line of String(data.get("settings") || "").split("\n")) {
    const at = line.indexOf("=");
    if (line.trim() === "") continue;
    if (at < 1) throw { field: "settings", message: `'${line.trim()}' is not section.field=value` };
    setPath(spec, line.slice(0, at).trim(), typed(line.slice(at + 1).trim()));
  }
  return spec;
}

function fieldOf(loc) {
  for (const name of FIELDS) if (loc === name || loc.startsWith(`${name}.`)) return name;
  if (loc.startsWith("supervisor")) return "supervisor";
  return loc.includes(".") || loc === "body" ? "settings" : null;
}

function showErrors(form, detail) {
  const unplaced = [];
  // Parts are "field.path: message" joined by "; "; a message may hold "; " itself.
  for (const part of detail.split(/; (?=[A-Za-z_][\w.]*: )/)) {
    const at = part.indexOf(": ");
    const field = at > 0 ? fieldOf(part.slice(0, at)) : null;
    const slot = field && form.querySelector(`.field-error[data-for="${field}"]`);
    if (slot) slot.textContent = slot.textContent ? `${slot.textContent}; ${part}` : part;
    else unplaced.push(part);
  }
  document.getElementById("submit-error").textContent = unplaced.join("; ");
}

async function submitJob(event) {
  event.preventDefault();
  const form = event.target;
  for (const slot of form.querySelectorAll(".field-error")) slot.textContent = "";
  document.getElementById("submit-error").textContent = "";
  try {
    const job = await shepherd.post("/jobs", specOf(form));
    window.location.assign(`/job/${job.id}`);
  } catch (e) {
    if (e.field) showErrors(form, `${e.field}: ${e.message}`);
    else showErrors(form, e.message);
  }
}

document.getElementById("submit").addEventListener("submit", submitJob);
