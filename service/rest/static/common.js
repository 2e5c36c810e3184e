// Shepherd dashboard: what every page shares. The session cookie goes with each request
// (same origin); a 401 means the session is gone, so the page shows the login page.
"use strict";

const shepherd = {
  async api(path, options = {}) {
    const response = await fetch(path, { credentials: "same-origin", ...options });
    if (response.status === 401 && !options.method) {
      // A read refused: the session is gone, and the page itself shows the login form.
      window.location.assign(window.location.pathname);
      throw new Error("logged out");
    }
    const type = response.headers.get("content-type") || "";
    const body = type.includes("json") ? await response.json() : await response.text();
    if (!response.ok) {
      const detail = response.status === 401
        ? "log in first: open the URL that shepherd serve printed"
        : body && body.detail;
      const error = new Error(detail || `HTTP ${response.status}`);
      error.status = response.status;
      throw error;
    }
    return body;
  },

  post(path, body) {
    return shepherd.api(path, {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: body === undefined ? undefined : JSON.stringify(body),
    });
  },

  number(value, digits = 2) {
    return value === null || value === undefined ? "–" : Number(value).toFixed(digits);
  },

  // The step before training that a running job is in (Q^G's fit, the RoA calibration),
  // with its count, rate and ETA; "" once it trains.
  phaseText(job) {
    const p = job.progress;
    if (job.status !== "running" || !p.phase || p.phase === "training") return "";
    const count = p.phase_total === null ? `${p.phase_done}` : `${p.phase_done} / ${p.phase_total}`;
    const rate = p.phase_rate === null ? "" : ` · ${shepherd.number(p.phase_rate, 1)} /s`;
    const eta = p.phase_eta_seconds === null ? "" : ` · ETA ${shepherd.duration(p.phase_eta_seconds)}`;
    return `${p.phase} ${count}${rate}${eta}`;
  },

  duration(seconds) {
    if (seconds === null || seconds === undefined) return "–";
    const s = Math.round(seconds);
    if (s < 60) return `${s} s`;
    if (s < 3600) return `${Math.floor(s / 60)} min ${s % 60} s`;
    return `${Math.floor(s / 3600)} h ${Math.floor((s % 3600) / 60)} min`;
  },

  supervisor(spec) {
    const section = spec.supervisor || {};
    return section.enabled ? section.estimator : "off";
  },

  cell(row, text, className) {
    const td = document.createElement("td");
    td.textContent = text;
    if (className) td.className = className;
    row.appendChild(td);
    return td;
  },
};

document.getElementById("logout").addEventListener("click", async () => {
  await fetch("/logout", { method: "POST", credentials: "same-origin" });
  window.location.assign("/");
});
