/* CalibBEV review page (service/ui). One dependency-free script, no build step.
 *
 * Every page reads the /v1 API, as any other client does: the API key is asked for once (when the API answers 401),
 * kept in this tab's sessionStorage and sent as X-API-Key; a loopback client of a server without keys sends none.
 * Overlay images are fetched with the key and shown as blob: URLs (an <img src> cannot carry a header).
 * API errors are shown as their problem+json title and detail. Data is put into the page as text, never as HTML.
 *
 * Pages (the path names the page, so each URL can be pasted):
 *   /ui/                 jobs: state, stage, progress (polled), verdict and drift per LiDAR, filter by rig and state
 *   /ui/jobs/{job_id}    one job: per-LiDAR verdict, evidence, cameras, overlay viewer, warnings, cancel / apply
 *   /ui/rigs             the registry's rigs
 *   /ui/rigs/{rig_id}    sensors, versions, a diff between two versions, each LiDAR's extrinsic over the versions
 *   /ui/upload           an MCAP log and a rig -> an upload (with its progress) and a calibration job
 */
"use strict";

const KEY_STORE = "calibbev.apiKey";
const PAGE_SIZE = 50;            // jobs per page (the bench, bench/ui.py, measures this page size)
const JOBS_POLL_MS = 2000;
const JOB_POLL_MS = 1000;
const HISTORY_MAX_VERSIONS = 100; // versions fetched for the drift plot (newest first)
const FINAL = new Set(["succeeded", "failed", "cancelled"]);
const ZOOMS = [1, 1.5, 2, 3, 4, 6, 8];

// ---------------------------------------------------------------------------------------------------------------------
// DOM
// ---------------------------------------------------------------------------------------------------------------------

function el(tag, props, ...children) {
  const e = document.createElement(tag);
  setProps(e, props);
  for (const c of children.flat(Infinity)) {
    if (c !== null && c !== undefined && c !== false) e.append(c instanceof Node ? c : String(c));
  }
  return e;
}

const SVG_NS = "http://www.w3.org/2000/svg";

function svg(tag, props, ...children) {
  const e = document.createElementNS(SVG_NS, tag);
  setProps(e, props);
  for (const c of children.flat(Infinity)) {
    if (c !== null && c !== undefined && c !== false) e.append(c instanceof Node ? c : String(c));
  }
  return e;
}

/** Replace ``target``'s children by ``children`` (nested lists flattened; null, undefined and false left out). */
function put(target, ...children) {
  target.replaceChildren(...children.flat(Infinity).filter((c) => c !== null && c !== undefined && c !== false));
  return target;
}

function setProps(e, props) {
  for (const [k, v] of Object.entries(props || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") e.setAttribute("class", v);
    else if (k === "text") e.textContent = v;
    else if (k === "dataset") for (const [dk, dv] of Object.entries(v)) e.dataset[dk] = String(dv);
    else if (k.startsWith("on") && typeof v === "function") e.addEventListener(k.slice(2), v);
    else if (v === true) e.setAttribute(k, "");
    else e.setAttribute(k, String(v));
  }
}

function fmt(x, digits = 3) {
  return x === null || x === undefined || Number.isNaN(Number(x)) ? "—" : Number(x).toFixed(digits);
}
const deg = (x, d = 3) => (x === null || x === undefined ? "—" : `${fmt(x, d)}°`);
const metres = (x, d = 4) => (x === null || x === undefined ? "—" : `${fmt(x, d)} m`);
const pct = (x) => (x === null || x === undefined ? "—" : `${Math.round(Number(x) * 100)} %`);

function when(iso) {
  if (!iso) return "—";
  const d = new Date(iso);
  if (Number.isNaN(d.getTime())) return String(iso);
  const p = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())} ${p(d.getHours())}:${p(d.getMinutes())}:` +
    `${p(d.getSeconds())}`;
}

function badge(value, title) {
  return el("span", {class: `badge b-${value}`, title, dataset: {value}, text: String(value).replace("_", " ")});
}

function progressBar(fraction, id) {
  const f = Math.max(0, Math.min(1, Number(fraction) || 0));
  return el("span", {class: "progress"}, el("progress", {id, max: "1", value: String(f)}),
    el("span", {class: "pct", text: `${Math.round(f * 100)} %`}));
}

function table(headers, rows, props) {
  return el("table", props,
    el("thead", null, el("tr", null, headers.map((h) => (typeof h === "string" ? el("th", {text: h}) : h)))),
    el("tbody", null, rows));
}

function kv(pairs, props) {
  return el("table", {class: "kv", ...props},
    el("tbody", null, pairs.filter(Boolean).map(([k, v]) => el("tr", null, el("th", {text: k}), el("td", null, v)))));
}

function facts(pairs) {
  return el("dl", {class: "facts"}, pairs.filter(Boolean).map(([k, v]) => [el("dt", {text: k}), el("dd", null, v)]));
}

const sensorPath = (id) => `/ui/rigs/${encodeURIComponent(id)}`;
const jobPath = (id) => `/ui/jobs/${encodeURIComponent(id)}`;

// ---------------------------------------------------------------------------------------------------------------------
// The API: the key, requests, problems
// ---------------------------------------------------------------------------------------------------------------------

class ApiError extends Error {
  constructor(status, problem) {
    super(problem.title || `HTTP ${status}`);
    this.status = status;
    this.problem = problem;
  }
}

function apiKey() {
  try { return sessionStorage.getItem(KEY_STORE) || ""; } catch (_) { return ""; }
}

function setApiKey(key) {
  if (key) sessionStorage.setItem(KEY_STORE, key); else sessionStorage.removeItem(KEY_STORE);
  showKeyState();
}

/** The problem document of an answer: its own problem+json members, or one made from the status and the text. */
function parseProblem(status, statusText, text) {
  let body = null;
  try { body = JSON.parse(text); } catch (_) { /* not JSON */ }
  if (body && typeof body === "object" && !Array.isArray(body) && (body.title || body.detail)) {
    return {status, ...body};
  }
  return {status, title: `${status} ${statusText || ""}`.trim(),
          detail: text ? String(text).slice(0, 400) : "the service answered with an empty body"};
}

async function api(path, opts = {}) {
  const headers = {...(opts.headers || {})};
  const key = apiKey();
  if (key) headers["X-API-Key"] = key;
  const init = {method: opts.method || "GET", headers, cache: "no-store"};
  if (opts.json !== undefined) {
    headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(opts.json);
  }
  let r;
  try {
    r = await fetch(path, init);
  } catch (e) {
    throw new ApiError(0, {title: "The service cannot be reached",
                           detail: `${init.method} ${path}: ${e && e.message ? e.message : e}`});
  }
  if (!r.ok) throw new ApiError(r.status, parseProblem(r.status, r.statusText, await r.text()));
  return r;
}

const getJSON = async (path) => (await api(path)).json();

function problemBox(p, context) {
  p = p || {};
  const meta = [p.status ? `HTTP ${p.status}` : null, p.code, p.request_id ? `request ${p.request_id}` : null];
  return el("div", {class: "problem", role: "alert", dataset: {status: p.status || 0, code: p.code || ""}},
    el("h3", {class: "problem-title", text: p.title || "Error"}),
    context ? el("p", {class: "problem-context", text: context}) : null,
    el("p", {class: "problem-detail", text: p.detail || ""}),
    Array.isArray(p.errors) && p.errors.length ?
      el("ul", {class: "problem-errors"}, p.errors.map((e) => el("li", {text: `${e.field}: ${e.message}`}))) : null,
    el("p", {class: "problem-meta", text: meta.filter(Boolean).join(" · ")}));
}

function asApiError(e) {
  if (e instanceof ApiError) return e;
  console.error(e);
  return new ApiError(0, {title: "The page failed", detail: String(e && e.message ? e.message : e)});
}

/** Show an error where it happened; a 401 asks for a key and runs ``retry`` once one is given. */
function report(target, e, retry, context) {
  e = asApiError(e);
  if (e.status === 401) {
    if (apiKey()) setApiKey("");  // the stored key was refused
    askForKey(e.problem, retry);
    if (target) put(target, el("p", {class: "muted", text: "Waiting for an API key…"}));
    return;
  }
  if (target) put(target, problemBox(e.problem, context));
}

function askForKey(problem, retry) {
  const box = document.getElementById("auth");
  const input = el("input", {id: "api-key", type: "password", autocomplete: "off", spellcheck: "false",
                             placeholder: "the key from CALIBBEV_API_KEYS"});
  const form = el("form", {id: "key-form", onsubmit: (ev) => {
    ev.preventDefault();
    const key = input.value.trim();
    if (!key) return;
    setApiKey(key);
    box.hidden = true;
    put(box);
    if (retry) retry();
  }}, el("label", {for: "api-key", text: "API key"}), input, el("button", {type: "submit", class: "primary",
                                                                           text: "Use this key"}));
  put(box, el("h2", {text: "This service needs an API key"}), problemBox(problem), form,
    el("p", {class: "hint", text: "The key is kept in this tab's session storage only and sent as the X-API-Key " +
                                  "header with every /v1 request."}));
  box.hidden = false;
  input.focus();
}

function showKeyState() {
  const span = document.getElementById("key-state");
  if (!span) return;
  put(span);
  if (apiKey()) {
    span.append("API key in use", el("button", {id: "forget-key", type: "button", text: "Forget key",
                                                onclick: () => { setApiKey(""); location.reload(); }}));
  }
}

/** Run ``fn`` every ``ms`` (after each run ends) while the tab is visible, until it returns false. */
function poll(fn, ms, onError) {
  let stopped = false;
  const tick = async () => {
    if (stopped) return;
    if (!document.hidden) {
      try {
        if ((await fn()) === false) { stopped = true; return; }
      } catch (e) {
        if (onError && onError(e) === false) { stopped = true; return; }
      }
    }
    setTimeout(tick, ms);
  };
  setTimeout(tick, ms);
  return () => { stopped = true; };
}

/** Download an artifact with the key (as a blob, saved under its name). */
async function download(url, name) {
  const blob = await (await api(url)).blob();
  const href = URL.createObjectURL(blob);
  const a = el("a", {href, download: name});
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(href), 60000);
}

// ---------------------------------------------------------------------------------------------------------------------
// Poses: rig JSON -> base_T_sensor, the change between two poses
// ---------------------------------------------------------------------------------------------------------------------

function quatToR(q) {
  let {qw: w, qx: x, qy: y, qz: z} = q;
  const n = Math.hypot(w, x, y, z) || 1;
  w /= n; x /= n; y /= n; z /= n;
  return [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
          [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
          [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]];
}

function matMul(A, B) {
  return A.map((row) => [0, 1, 2].map((j) => row[0] * B[0][j] + row[1] * B[1][j] + row[2] * B[2][j]));
}
const matVec = (A, v) => A.map((row) => row[0] * v[0] + row[1] * v[1] + row[2] * v[2]);
const transpose = (A) => [0, 1, 2].map((i) => [A[0][i], A[1][i], A[2][i]]);

function extrinsicPose(e) {
  return {R: quatToR(e.rotation), t: [e.translation.x, e.translation.y, e.translation.z]};
}

/** ``a`` after ``b``: (a ∘ b)(p) = a(b(p)). */
function compose(a, b) {
  const t = matVec(a.R, b.t);
  return {R: matMul(a.R, b.R), t: [t[0] + a.t[0], t[1] + a.t[1], t[2] + a.t[2]]};
}

/** ``base_T_sensor`` of every sensor of a rig document (walking each frame's parent chain to the base frame). */
function sensorPoses(rig) {
  const ext = new Map();
  for (const f of rig.frames || []) ext.set(f.frame_id, f.extrinsic);
  for (const s of rig.sensors) ext.set(s.frame_id, s.extrinsic);
  const base = rig.base_frame || "base_link";
  const out = new Map();
  for (const s of rig.sensors) {
    let T = {R: [[1, 0, 0], [0, 1, 0], [0, 0, 1]], t: [0, 0, 0]};
    let frame = s.frame_id;
    for (let hops = 0; frame !== base && hops < 64; hops++) {
      const e = ext.get(frame);
      if (!e) break;
      T = compose(extrinsicPose(e), T);
      frame = e.parent;
    }
    out.set(s.id, T);
  }
  return out;
}

/** The rotation angle (degrees) of Ra^T Rb, from atan2 of its sine and cosine parts (exact for small angles). */
function angleBetween(Ra, Rb) {
  const M = matMul(transpose(Ra), Rb);
  const c = (M[0][0] + M[1][1] + M[2][2] - 1) / 2;
  const s = Math.hypot(M[2][1] - M[1][2], M[0][2] - M[2][0], M[1][0] - M[0][1]) / 2;
  return (Math.atan2(s, c) * 180) / Math.PI;
}

function poseChange(a, b) {
  const d = [b.t[0] - a.t[0], b.t[1] - a.t[1], b.t[2] - a.t[2]];
  return {rot_deg: angleBetween(a.R, b.R), trans_m: Math.hypot(...d), d};
}

/** Roll, pitch, yaw (degrees, R = Rz(yaw) Ry(pitch) Rx(roll)). */
function rpy(R) {
  const r2d = 180 / Math.PI;
  return [Math.atan2(R[2][1], R[2][2]) * r2d, Math.asin(Math.max(-1, Math.min(1, -R[2][0]))) * r2d,
          Math.atan2(R[1][0], R[0][0]) * r2d];
}

// ---------------------------------------------------------------------------------------------------------------------
// Jobs
// ---------------------------------------------------------------------------------------------------------------------

function lidarLines(job) {
  if (job.state === "failed" && job.error) {
    return el("span", {class: "b-failed", title: job.error.detail || "", text: job.error.title || "failed"});
  }
  if (!job.summary || !job.summary.length) return el("span", {class: "muted", text: "—"});
  return job.summary.map((s) => el("div", {class: "lidar-line", dataset: {lidarId: s.lidar_id, verdict: s.verdict || "",
                                                                        drift: s.drift}},
    el("span", {class: "mono", text: `${s.lidar_id} `}),
    s.verdict ? badge(s.verdict) : el("span", {class: "muted", text: "no verdict"}), " ",
    s.drift ? badge("drift", "the LiDAR moved beyond the drift threshold") : null, " ",
    el("span", {class: "delta", title: "change from the prior",
                text: `${deg(s.delta_from_prior.rot_deg, 2)} / ${metres(s.delta_from_prior.trans_m, 3)}`}),
    s.suspect_cameras && s.suspect_cameras.length ?
      el("span", {class: "b-suspect", text: ` suspect: ${s.suspect_cameras.join(", ")}`}) : null));
}

function rigCell(job) {
  if (!job.rig_id) return el("span", {title: "the rig was sent with the job", text: `${job.rig_name} (inline)`});
  return el("a", {href: sensorPath(job.rig_id), text: `${job.rig_id} v${job.rig_version}`});
}

function jobRow(job) {
  return el("tr", {dataset: {jobId: job.id, state: job.state}},
    el("td", null, el("a", {class: "mono", href: jobPath(job.id), text: job.id})),
    el("td", {class: "created", text: when(job.created_at)}),
    el("td", {class: "rig"}, rigCell(job)),
    el("td", {class: "state"}, badge(job.state), job.cancel_requested && !FINAL.has(job.state) ?
      el("span", {class: "muted", text: " cancel requested"}) : null),
    el("td", {class: "stage", text: job.stage}),
    el("td", {class: "progress-cell"}, progressBar(job.progress)),
    el("td", {class: "lidars"}, lidarLines(job)),
    el("td", {class: "num", text: job.duration_s === null || job.duration_s === undefined ? "—" :
                                  `${fmt(job.duration_s, 1)} s`}));
}

async function jobsPage(main) {
  const q = new URLSearchParams(location.search);
  const rigId = q.get("rig_id") || "";
  const state = q.get("state") || "";
  const cursor = q.get("cursor") || "";
  const rigs = await getJSON("/v1/rigs?limit=200");
  const go = (changes) => {
    const next = new URLSearchParams(location.search);
    for (const [k, v] of Object.entries(changes)) if (v) next.set(k, v); else next.delete(k);
    location.search = next.toString();
  };
  const rigIds = rigs.items.map((r) => r.id);
  if (rigId && !rigIds.includes(rigId)) rigIds.unshift(rigId);
  const rigSelect = el("select", {id: "filter-rig", onchange: () => go({rig_id: rigSelect.value, cursor: ""})},
    el("option", {value: "", text: "all rigs"}), rigIds.map((id) => el("option", {value: id, text: id,
                                                                                selected: id === rigId})));
  const stateSelect = el("select", {id: "filter-state", onchange: () => go({state: stateSelect.value, cursor: ""})},
    el("option", {value: "", text: "any state"}),
    ["queued", "running", "succeeded", "failed", "cancelled"].map((s) => el("option", {value: s, text: s,
                                                                                    selected: s === state})));
  const body = el("tbody", {id: "jobs-body"});
  const status = el("div", {id: "poll-status", class: "hint"});
  const pager = el("div", {class: "pager"});
  put(main,
    el("h1", {text: "Calibration jobs"}),
    el("div", {class: "filters"}, el("label", {for: "filter-rig", text: "Rig"}), rigSelect,
      el("label", {for: "filter-state", text: "State"}), stateSelect, el("a", {href: "/ui/upload",
                                                                             text: "Upload a log →"})),
    el("table", {id: "jobs"}, el("thead", null, el("tr", null, ["Job", "Created", "Rig", "State", "Stage", "Progress",
                                                               "Verdict and drift per LiDAR", "Run time"]
      .map((h) => el("th", {text: h})))), body),
    pager, status);

  const load = async () => {
    const params = new URLSearchParams({limit: String(PAGE_SIZE)});
    if (rigId) params.set("rig_id", rigId);
    if (state) params.set("state", state);
    if (cursor) params.set("cursor", cursor);
    const list = await getJSON(`/v1/calibration-jobs?${params}`);
    put(body, ...(list.items.length ? list.items.map(jobRow) :
      [el("tr", {class: "empty"}, el("td", {colspan: "8", class: "muted", text: "No jobs" +
        (rigId ? ` of rig ${rigId}` : "") + (state ? ` in state ${state}` : "") + "."}))]));
    const filtersOnly = {...(rigId && {rig_id: rigId}), ...(state && {state})};
    put(pager,
      cursor ? el("a", {id: "newest", href: "?" + new URLSearchParams(filtersOnly), text: "← Newest"}) : null,
      list.next_cursor ? el("a", {id: "older", text: "Older jobs →",
                                  href: "?" + new URLSearchParams({...filtersOnly, cursor: list.next_cursor})}) : null);
    status.textContent = `Updated ${when(new Date().toISOString())}; refreshed every ${JOBS_POLL_MS / 1000} s.`;
    main.dataset.loaded = "true";
  };
  await load();
  poll(load, JOBS_POLL_MS, (e) => {
    e = asApiError(e);
    if (e.status === 401) { report(null, e, () => run(jobsPage)); return false; }
    put(status, problemBox(e.problem, "The list could not be refreshed; trying again."));
    return true;
  });
}

// ---------------------------------------------------------------------------------------------------------------------
// One job
// ---------------------------------------------------------------------------------------------------------------------

function jobFacts(job) {
  return facts([
    ["State", el("span", {id: "job-state", dataset: {state: job.state}}, badge(job.state),
                 job.cancel_requested && !FINAL.has(job.state) ? " (cancel requested)" : "")],
    ["Stage", el("span", {id: "job-stage", text: job.stage})],
    ["Progress", progressBar(job.progress, "job-progress")],
    ["Rig", rigCell(job)],
    job.upload_id ? ["Upload", el("span", {class: "mono", text: job.upload_id})] : ["Source", job.source],
    ["Attempts", `${job.attempts} of ${job.max_attempts}`],
    ["Created", when(job.created_at)],
    ["Started", when(job.started_at)],
    ["Finished", when(job.finished_at)],
    ["Run time", job.duration_s === null || job.duration_s === undefined ? "—" : `${fmt(job.duration_s, 1)} s`],
    ["Options", el("code", {text: JSON.stringify(job.options)})],
    job.notes && job.notes.length ? ["Notes", el("ul", null, job.notes.map((n) => el("li", {text: n})))] : null,
  ]);
}

async function jobPage(main, jobId) {
  const url = `/v1/calibration-jobs/${encodeURIComponent(jobId)}`;
  let job = await getJSON(url);
  const head = el("section", {class: "panel", id: "job-head"});
  const actions = el("div", {class: "actions", id: "job-actions"});
  const message = el("div", {id: "action-result"});
  const body = el("div", {id: "job-body"});
  put(main, el("h1", null, "Job ", el("span", {class: "mono", text: job.id})), head, actions, message, body);
  let resultShown = false;
  let stopPolling = null;

  const render = async () => {
    put(head, jobFacts(job), job.error ? problemBox(job.error, "The job failed:") : null);
    renderActions();
    if (job.state === "succeeded" && !resultShown) {
      resultShown = true;
      const result = await getJSON(`${url}/result`);
      renderResult(body, job, result);
    }
    main.dataset.state = job.state;
  };
  const refresh = async () => {
    job = await getJSON(url);
    await render();
    return !FINAL.has(job.state);
  };
  const startPolling = () => {
    if (stopPolling || FINAL.has(job.state)) return;
    stopPolling = poll(refresh, JOB_POLL_MS, (e) => {
      e = asApiError(e);
      if (e.status === 401) { report(message, e, () => { stopPolling = null; startPolling(); }); return false; }
      put(message, problemBox(e.problem, "The job's state could not be refreshed; trying again."));
      return true;
    });
  };

  function renderActions() {
    const live = job.state === "queued" || job.state === "running";
    const cancel = live ? el("button", {id: "cancel-job", type: "button", class: "danger",
                                        disabled: job.cancel_requested,
                                        text: job.cancel_requested ? "Cancel requested" : "Cancel job",
                                        onclick: () => doCancel(cancel)}) : null;
    let apply = null;
    if (job.state === "succeeded") {
      apply = job.rig_id ?
        el("button", {id: "apply-result", type: "button", class: "primary",
                      text: `Apply to rig ${job.rig_id} as a new version`, onclick: () => doApply(apply),
                      title: "needs an admin key; calibrated LiDARs take the estimate, the others keep their pose; " +
                             "earlier versions stay readable"}) :
        el("button", {id: "apply-result", type: "button", disabled: true, text: "Apply (no registry rig)",
                      title: "this job's rig was sent inline: there is no registry rig to add a version to"});
    }
    put(actions, ...[cancel, apply].filter(Boolean));
  }

  async function doCancel(button) {
    button.disabled = true;
    try {
      const r = await api(`${url}:cancel`, {method: "POST"});
      job = await r.json();
      put(message, el("div", {class: "notice", id: "cancel-done", text: job.state === "cancelled" ?
        "The job was cancelled." : "Cancellation requested: the job stops at its next batch."}));
      await render();
      startPolling();
    } catch (e) {
      button.disabled = false;
      report(message, e, () => doCancel(button), "The job could not be cancelled:");
    }
  }

  async function doApply(button) {
    button.disabled = true;
    try {
      const r = await api(`/v1/rigs/${encodeURIComponent(job.rig_id)}:apply?job_id=${encodeURIComponent(job.id)}`,
                          {method: "POST"});
      const rig = await r.json();
      put(message, el("div", {class: "notice", id: "apply-done", dataset: {version: rig.version}},
        `Applied: rig ${rig.rig_id} is now at version ${rig.version} (from version ${rig.base_version}). `,
        el("a", {href: sensorPath(rig.rig_id), text: "Open the rig →"})));
    } catch (e) {
      button.disabled = false;
      report(message, e, () => doApply(button), "The result could not be applied:");
    }
  }

  await render();
  startPolling();
}

function uncertaintyText(u) {
  if (!u) return "—";
  return `±${deg(u.rot_deg)} / ±${metres(u.trans_m)} (${u.method})`;
}

function renderResult(body, job, res) {
  const warnings = [...res.warnings.map((w) => ["", w]),
                    ...res.lidars.flatMap((l) => (l.warnings || []).map((w) => [l.lidar_id, w]))];
  const artifacts = res.artifacts || [];
  put(body,
    el("section", {class: "panel", id: "warnings"}, el("h2", {text: `Warnings (${warnings.length})`}),
      warnings.length ? el("ul", {class: "warnings"}, warnings.map(([lid, w]) => el("li", null,
        lid ? el("span", {class: "mono", text: `${lid}: `}) : null, w))) :
        el("p", {class: "muted", text: "None."})),
    ...res.lidars.map((l) => lidarSection(job, l, artifacts)),
    el("section", {class: "panel", id: "run"}, el("h2", {text: "Run"}), facts([
      ["Model", `${res.model.id} (${res.model.preset}, calibbev ${res.model.version}, ${res.model.precision})`],
      ["Frames read", String(res.frames_total)],
      ["Timings", el("code", {text: Object.entries(res.timings_s || {}).map(([k, v]) => `${k} ${fmt(v, 2)} s`)
        .join(", ") || "—"})],
      ["Artifacts", artifacts.length ? el("ul", {id: "artifacts"}, artifacts.map((a) => el("li", null,
        el("button", {type: "button", class: "download", dataset: {name: a}, text: a,
                      onclick: (ev) => download(`/v1/calibration-jobs/${encodeURIComponent(job.id)}/artifacts/` +
                                                `${encodeURIComponent(a)}`, a)
                        .catch((e) => report(ev.target.parentElement, e, null, `${a} could not be downloaded:`))}))))
        : "—"],
    ])));
}

function lidarSection(job, l, artifacts) {
  const viewer = overlayViewer(job.id, l.lidar_id);
  const sheet = artifacts.find((a) => a === `overlays_${l.lidar_id.replace(/[^A-Za-z0-9_.-]/g, "_")}.png`);
  const u = l.uncertainty || {};
  const camRows = l.cameras.map((c) => el("tr", {dataset: {cameraId: c.camera_id, status: c.status}},
    el("td", {class: "mono", text: c.camera_id}),
    el("td", null, badge(c.status)),
    el("td", {class: "message", text: c.message}),
    el("td", {class: "num", text: String(c.points_in_view)}),
    el("td", {class: "num", text: pct(c.coverage)}),
    el("td", {class: "num", text: fmt(c.feature_score, 3)}),
    el("td", {class: "num", text: fmt(c.edge_score, 2)}),
    el("td", {class: "num disagreement", text: c.disagreement ?
      `${deg(c.disagreement.rot_deg, 2)} / ${metres(c.disagreement.trans_m, 3)}` : "—"}),
    el("td", {class: "num", text: fmt(c.focal_scale, 3)}),
    el("td", {class: "num camera-delay", dataset: {off: c.timing && c.timing.off ? "true" : "false"},
              title: c.timing ? cameraDelayTitle(c.timing) : "not profiled", text: cameraDelay(c.timing)}),
    el("td", null, c.overlay ? el("button", {type: "button", class: "show-overlay", dataset: {overlay: c.overlay},
                                             text: "View overlay",
                                             onclick: () => viewer.show(c.overlay, `${l.lidar_id} → ${c.camera_id}`,
                                                                        true)}) :
      el("span", {class: "muted", text: "none"}))));
  const ev = l.evidence;
  const ea = l.edge_alignment;
  return el("section", {class: "panel lidar", dataset: {lidarId: l.lidar_id, verdict: l.verdict || ""}},
    el("h2", null, `LiDAR ${l.lidar_id} `, l.verdict ? badge(l.verdict) : el("span", {class: "muted",
                                                                                      text: "no verdict"}), " ",
      l.drift ? badge("drift", "moved beyond the drift threshold") : null),
    el("p", {class: "verdict-reason", text: l.verdict_reason || ""}),
    kv([
      ["Change from prior", el("span", {class: "delta-from-prior", dataset: {rotDeg: l.delta_from_prior.rot_deg,
                                                                             transM: l.delta_from_prior.trans_m},
                                        text: `${deg(l.delta_from_prior.rot_deg)} / ` +
                                              `${metres(l.delta_from_prior.trans_m)}`})],
      ["Uncertainty", el("span", {class: "uncertainty", text: uncertaintyText(u)})],
      u.bound_rot_deg !== null && u.bound_rot_deg !== undefined ?
        ["Bound", `${deg(u.bound_rot_deg)} / ${metres(u.bound_trans_m)} (how far from the truth it may be)`] : null,
      u.kept_from_prior && u.kept_from_prior.length ?
        ["Kept from prior", el("span", {class: "kept-from-prior",
                                        text: `${u.kept_from_prior.join(", ")} (not pinned down by this log)`})] : null,
      u.weak_directions && u.weak_directions.length ?
        ["Not pinned down", el("span", {class: "weak-directions",
                                        text: `${u.weak_directions.join(", ")} (the LiDAR's axes)`})] : null,
      u.bootstrap ? ["Bootstrap", `${Math.round(u.bootstrap.level * 100)} %: ±${deg(u.bootstrap.rot_deg)} / ` +
                                  `±${metres(u.bootstrap.trans_m)}`] : null,
      ["Frames", `${l.frames_used} used, ${l.frames_rejected} rejected`],
      ["Translation", `x ${fmt(l.translation.x, 4)}, y ${fmt(l.translation.y, 4)}, z ${fmt(l.translation.z, 4)} m`],
      ["Rotation", `qw ${fmt(l.rotation.qw, 5)}, qx ${fmt(l.rotation.qx, 5)}, qy ${fmt(l.rotation.qy, 5)}, ` +
                   `qz ${fmt(l.rotation.qz, 5)}`],
    ]),
    ev ? evidenceDetails(ev) : el("p", {class: "muted", text: "No evidence: there was nothing to score."}),
    ea ? edgeDetails(ea) : null,
    el("h3", {text: "Cameras"}),
    table(["Camera", "Status", "Message", el("th", {class: "num", text: "Points in view"}),
           el("th", {class: "num", text: "Coverage"}), el("th", {class: "num", text: "Feature score"}),
           el("th", {class: "num", text: "Edge score"}), el("th", {class: "num", text: "Disagreement"}),
           el("th", {class: "num", text: "Focal scale"}), el("th", {class: "num", text: "Delay"}), "Overlay"], camRows,
          {class: "cameras"}),
    sheet ? el("p", null, el("button", {type: "button", class: "show-sheet", text: "View the contact sheet",
                                        onclick: () => viewer.show(sheet, `${l.lidar_id}: every camera`, false)})) :
      null,
    viewer.root);
}

function evidenceDetails(ev) {
  return el("details", {class: "evidence"}, el("summary", {text: "Evidence"}),
    kv([
      ["Held-out cost", `prior ${fmt(ev.prior_cost, 4)} → result ${fmt(ev.result_cost, 4)}` +
                        (ev.p_value === null || ev.p_value === undefined ? "" : ` (p = ${fmt(ev.p_value, 4)})`)],
      ["Decision rule", `p ≤ ${ev.alpha} and a gain of at least ${pct(ev.min_gain)}`],
      ["Scored", `${ev.frames} frames, ${ev.views} views, ${ev.samples} samples, ${ev.folds} folds, ` +
                 `τ ${fmt(ev.tau_px, 1)} px`],
    ]),
    ev.candidates && ev.candidates.length ? table(["Candidate", el("th", {class: "num", text: "From prior"}),
      el("th", {class: "num", text: "Held-out cost"}), el("th", {class: "num", text: "Gain"}),
      el("th", {class: "num", text: "p"})], ev.candidates.map((c) => el("tr", null,
      el("td", {text: c.name}), el("td", {class: "num", text: `${deg(c.from_prior.rot_deg, 2)} / ` +
                                                           `${metres(c.from_prior.trans_m, 3)}`}),
      el("td", {class: "num", text: fmt(c.held_out_cost, 4)}), el("td", {class: "num", text: pct(c.gain)}),
      el("td", {class: "num", text: fmt(c.p_value, 4)})))) : null,
    ev.cameras && ev.cameras.length ? table(["Camera", el("th", {class: "num", text: "Views"}),
      el("th", {class: "num", text: "Samples"}), el("th", {class: "num", text: "Prior cost"}),
      el("th", {class: "num", text: "Result cost"})], ev.cameras.map((c) => el("tr", null,
      el("td", {class: "mono", text: c.camera_id}), el("td", {class: "num", text: String(c.views)}),
      el("td", {class: "num", text: String(c.samples)}), el("td", {class: "num", text: fmt(c.prior_cost, 4)}),
      el("td", {class: "num", text: fmt(c.result_cost, 4)})))) : null);
}

function edgeDetails(ea) {
  return el("details", {class: "edge-alignment"}, el("summary", {text: "Edge alignment"}), kv([
    ["Applied", `${ea.applied ? "yes" : "no"}: ${ea.reason}`],
    ["Start", ea.start],
    ["Change from the network", `${deg(ea.change_from_network.rot_deg)} / ${metres(ea.change_from_network.trans_m)}`],
    ["Cost", `${fmt(ea.cost_start, 4)} → ${fmt(ea.cost, 4)}`],
    ["Samples", `${ea.samples} in ${ea.frames} frames, ${ea.inliers} within 1.5 px of an edge`],
    ea.excluded_cameras && ea.excluded_cameras.length ? ["Left out", ea.excluded_cameras.join(", ")] : null,
    ea.texture_edges !== null && ea.texture_edges !== undefined ?
      ["Texture edges", `${ea.texture_edges ? "used" : "not used"} (gain ${fmt(ea.texture_gain, 3)})`] : null,
    ea.timing ? ["Camera timing", cameraTiming(ea.timing)] : null,
  ]));
}

/** The overlay viewer of one LiDAR: an artifact fetched with the key, its prior (left) or result (right) half or
 * both, zoomed 1x to 8x inside a scrolling viewport. The engine's overlays put the prior on the left and the result
 * on the right of one PNG (calibbev/overlays.py), so "before" and "after" are the two halves of the same image. */
function overlayViewer(jobId, lidarId) {
  const blobs = new Map();
  const st = {name: "", halves: true, mode: "after", zoom: 1, width: 0, height: 0};
  const img = el("img", {class: "overlay-img", alt: ""});
  const frame = el("div", {class: "frame"}, img);
  const viewport = el("div", {class: "viewport"}, frame);
  const caption = el("p", {class: "caption"});
  const btn = (mode, text) => el("button", {type: "button", class: `mode mode-${mode}`, dataset: {mode}, text,
                                            onclick: () => { st.mode = mode; layout(); }});
  const modes = [btn("before", "Before (prior)"), btn("after", "After (result)"), btn("both", "Side by side")];
  const zoomLabel = el("span", {class: "zoom-label"});
  const zoomBy = (step) => {
    const i = Math.max(0, Math.min(ZOOMS.length - 1, ZOOMS.indexOf(st.zoom) + step));
    st.zoom = ZOOMS[i];
    layout();
  };
  const toolbar = el("div", {class: "toolbar"}, modes, el("span", {class: "muted", text: "zoom"}),
    el("button", {type: "button", class: "zoom-out", text: "−", title: "zoom out", onclick: () => zoomBy(-1)}),
    zoomLabel,
    el("button", {type: "button", class: "zoom-in", text: "+", title: "zoom in", onclick: () => zoomBy(1)}),
    el("button", {type: "button", class: "zoom-fit", text: "Fit", onclick: () => { st.zoom = 1; layout(); }}));
  const error = el("div", {class: "viewer-error"});
  const root = el("div", {class: "viewer", hidden: true, dataset: {lidarId}},
    el("h3", {text: "Overlay"}), caption, toolbar, error, viewport);

  function layout() {
    const half = st.halves && st.mode !== "both";
    const w = st.width ? (half ? st.width / 2 : st.width) : 4;
    const h = st.height || 3;
    frame.style.aspectRatio = `${w} / ${h}`;
    // zoom 1 fits the viewport's width and its height (70vh); each step enlarges that, and the viewport scrolls
    frame.style.width = `calc(min(100%, ${(70 * w / h).toFixed(3)}vh) * ${st.zoom})`;
    frame.classList.toggle("zoomed", frame.getBoundingClientRect().width > w * 1.01);
    img.style.width = half ? "200%" : "100%";
    img.style.left = half && st.mode === "after" ? "-100%" : "0";
    for (const b of modes) {
      b.setAttribute("aria-pressed", String(b.dataset.mode === st.mode));
      b.disabled = !st.halves && b.dataset.mode !== "both";
    }
    zoomLabel.textContent = `${st.zoom}×`;
    Object.assign(root.dataset, {mode: st.halves ? st.mode : "both", zoom: st.zoom, name: st.name});
  }

  async function show(name, text, halves) {
    st.name = name;
    st.halves = halves;
    if (!halves) st.mode = "both";
    else if (st.mode === "both" && !root.dataset.name) st.mode = "after";
    root.hidden = false;
    root.dataset.loaded = "false";
    caption.textContent = halves ? `${text}: the prior on the left, the result on the right of ${name}` :
      `${text} (${name})`;
    put(error);
    try {
      let href = blobs.get(name);
      if (!href) {
        const url = `/v1/calibration-jobs/${encodeURIComponent(jobId)}/artifacts/${encodeURIComponent(name)}`;
        href = URL.createObjectURL(await (await api(url)).blob());
        blobs.set(name, href);
      }
      img.src = href;
      await img.decode();
      st.width = img.naturalWidth;
      st.height = img.naturalHeight;
      layout();
      root.dataset.loaded = "true";
      root.scrollIntoView({block: "nearest"});
    } catch (e) {
      report(error, e, () => show(name, text, halves), `The overlay ${name} could not be shown:`);
    }
  }

  layout();
  return {root, show};
}

// ---------------------------------------------------------------------------------------------------------------------
// Rigs
// ---------------------------------------------------------------------------------------------------------------------

async function rigsPage(main) {
  const cursor = new URLSearchParams(location.search).get("cursor") || "";
  const list = await getJSON(`/v1/rigs?limit=100${cursor ? `&cursor=${encodeURIComponent(cursor)}` : ""}`);
  put(main, el("h1", {text: "Rigs"}),
    list.items.length ? table(["Rig", "Name", el("th", {class: "num", text: "Latest version"}), "Updated", "Jobs"],
      list.items.map((r) => el("tr", {dataset: {rigId: r.id}},
        el("td", null, el("a", {class: "mono", href: sensorPath(r.id), text: r.id})), el("td", {text: r.name}),
        el("td", {class: "num", text: String(r.latest_version)}), el("td", {text: when(r.updated_at)}),
        el("td", null, el("a", {href: `/ui/?rig_id=${encodeURIComponent(r.id)}`, text: "jobs"})))), {id: "rigs"}) :
      el("p", {class: "muted", text: "No rigs yet: create one with POST /v1/rigs, calibbev-client, or the upload " +
                                     "page's rig form."}),
    list.next_cursor ? el("p", {class: "pager"}, el("a", {href: `?cursor=${encodeURIComponent(list.next_cursor)}`,
                                                          text: "More rigs →"})) : null);
  main.dataset.loaded = "true";
}

function sensorTable(rig) {
  const poses = sensorPoses(rig);
  return table(["Sensor", "Type", "Frame", "Parent", el("th", {class: "num", text: "x, y, z (m)"}),
                el("th", {class: "num", text: "roll, pitch, yaw (°)"}), "Source", "Intrinsics",
                el("th", {class: "num", text: "In the base frame: x, y, z (m)"})],
    rig.sensors.map((s) => {
      const e = s.extrinsic;
      const r = rpy(quatToR(e.rotation));
      const b = poses.get(s.id).t;
      const i = s.intrinsics;
      return el("tr", {dataset: {sensorId: s.id}},
        el("td", {class: "mono", text: s.id}), el("td", {text: s.type}), el("td", {class: "mono", text: s.frame_id}),
        el("td", {class: "mono", text: e.parent}),
        el("td", {class: "num", text: [e.translation.x, e.translation.y, e.translation.z].map((v) => fmt(v, 4))
          .join(", ")}),
        el("td", {class: "num", text: r.map((v) => fmt(v, 3)).join(", ")}), el("td", {text: e.source}),
        el("td", {text: i ? `${i.width}×${i.height}, f ${fmt(i.fx, 1)}/${fmt(i.fy, 1)}, ${i.distortion_model}` :
                            "—"}),
        el("td", {class: "num", text: b.map((v) => fmt(v, 4)).join(", ")}));
    }), {class: "sensors"});
}

/** Per sensor: how its pose in the base frame changed from rig ``a`` to rig ``b``. */
function diffRigs(a, b) {
  const pa = sensorPoses(a), pb = sensorPoses(b);
  const byId = (rig) => new Map(rig.sensors.map((s) => [s.id, s]));
  const sa = byId(a), sb = byId(b);
  const ids = [...new Set([...sa.keys(), ...sb.keys()])];
  return ids.map((id) => {
    if (!sa.has(id)) return {id, type: sb.get(id).type, status: "added"};
    if (!sb.has(id)) return {id, type: sa.get(id).type, status: "removed"};
    const c = poseChange(pa.get(id), pb.get(id));
    const intr = JSON.stringify(sa.get(id).intrinsics || null) !== JSON.stringify(sb.get(id).intrinsics || null);
    const moved = c.rot_deg > 1e-9 || c.trans_m > 1e-12;
    return {id, type: sa.get(id).type, status: moved || intr ? "changed" : "unchanged", intrinsics: intr, ...c};
  });
}

async function rigPage(main, rigId) {
  const base = `/v1/rigs/${encodeURIComponent(rigId)}`;
  const [latest, versions] = await Promise.all([getJSON(base), getJSON(`${base}/versions`)]);
  const items = [...versions.items].sort((x, y) => x.version - y.version);
  const docs = new Map([[latest.version, latest.rig]]);
  const rigOf = async (n) => {
    if (!docs.has(n)) docs.set(n, (await getJSON(`${base}/versions/${n}`)).rig);
    return docs.get(n);
  };
  const versionOptions = (selected) => items.map((v) => el("option", {value: String(v.version), selected:
    v.version === selected, text: `v${v.version} (${v.source}, ${when(v.created_at)})`}));
  const first = items.length > 1 ? items[items.length - 2].version : latest.version;
  const selA = el("select", {id: "diff-a"}, versionOptions(first));
  const selB = el("select", {id: "diff-b"}, versionOptions(latest.version));
  const diffOut = el("div", {id: "diff"});
  const history = el("div", {id: "history"}, el("p", {class: "muted", text: "Loading the versions…"}));

  put(main,
    el("h1", null, "Rig ", el("span", {class: "mono", text: latest.rig_id}), ` — ${latest.rig.name}`),
    el("section", {class: "panel"}, facts([
      ["Latest version", el("span", {id: "rig-latest", text: String(latest.latest_version)})],
      ["Base frame", latest.rig.base_frame],
      ["Updated", when(items.length ? items[items.length - 1].created_at : latest.created_at)],
      ["Jobs", el("a", {href: `/ui/?rig_id=${encodeURIComponent(rigId)}`, text: "the jobs of this rig"})],
      ["New job", el("a", {href: `/ui/upload?rig_id=${encodeURIComponent(rigId)}`, text: "upload a log for it"})],
    ])),
    el("section", {class: "panel"}, el("h2", {text: `Sensors (version ${latest.version})`}), sensorTable(latest.rig)),
    el("section", {class: "panel"}, el("h2", {text: "Versions"}),
      table(["Version", "Created", "Source", "Job", "Based on", "By", "SHA-256"], [...items].reverse().map((v) =>
        el("tr", {dataset: {version: v.version, source: v.source}},
          el("td", {class: "num", text: `v${v.version}`}), el("td", {text: when(v.created_at)}),
          el("td", {text: v.source}),
          el("td", null, v.source_job_id ? el("a", {class: "mono", href: jobPath(v.source_job_id),
                                                    text: v.source_job_id}) : "—"),
          el("td", {text: v.base_version ? `v${v.base_version}` : "—"}), el("td", {text: v.created_by || "—"}),
          el("td", {class: "mono", text: v.sha256.slice(0, 12)}))), {id: "versions"})),
    el("section", {class: "panel"}, el("h2", {text: "Difference between two versions"}),
      el("div", {class: "filters"}, el("label", {for: "diff-a", text: "from"}), selA,
        el("label", {for: "diff-b", text: "to"}), selB), diffOut),
    el("section", {class: "panel"}, el("h2", {text: "Each LiDAR's extrinsic over the versions"}), history));

  const showDiff = async () => {
    const na = Number(selA.value), nb = Number(selB.value);
    try {
      const [a, b] = await Promise.all([rigOf(na), rigOf(nb)]);
      const rows = diffRigs(a, b);
      put(diffOut, table(["Sensor", "Type", "Status", el("th", {class: "num", text: "Rotation"}),
        el("th", {class: "num", text: "Translation"}), el("th", {class: "num", text: "Δx, Δy, Δz (m, base frame)"}),
        "Intrinsics"], rows.map((r) => el("tr", {dataset: {sensorId: r.id, status: r.status,
                                                          rotDeg: r.rot_deg ?? "", transM: r.trans_m ?? ""}},
        el("td", {class: "mono", text: r.id}), el("td", {text: r.type}), el("td", {text: r.status}),
        el("td", {class: "num rot", text: r.rot_deg === undefined ? "—" : deg(r.rot_deg, 4)}),
        el("td", {class: "num trans", text: r.trans_m === undefined ? "—" : metres(r.trans_m, 4)}),
        el("td", {class: "num", text: r.d ? r.d.map((v) => fmt(v, 4)).join(", ") : "—"}),
        el("td", {text: r.intrinsics ? "changed" : r.status === "changed" || r.status === "unchanged" ? "same" :
                        "—"}))),
      {id: "diff-table", dataset: {from: na, to: nb}}));
    } catch (e) {
      report(diffOut, e, showDiff, "The versions could not be compared:");
    }
  };
  selA.addEventListener("change", showDiff);
  selB.addEventListener("change", showDiff);
  await showDiff();
  await showHistory(history, items, rigOf);
  main.dataset.loaded = "true";
}

async function mapLimited(values, limit, fn) {
  const out = new Array(values.length);
  let next = 0;
  const worker = async () => {
    while (next < values.length) {
      const i = next++;
      out[i] = await fn(values[i]);
    }
  };
  await Promise.all(Array.from({length: Math.min(limit, values.length)}, worker));
  return out;
}

async function showHistory(target, items, rigOf) {
  const shown = items.slice(-HISTORY_MAX_VERSIONS);
  let docs;
  try {
    docs = await mapLimited(shown.map((v) => v.version), 6, rigOf);
  } catch (e) {
    report(target, e, () => showHistory(target, items, rigOf), "The versions could not be read:");
    return;
  }
  const lidarIds = [...new Set(docs.flatMap((d) => d.sensors.filter((s) => s.type === "lidar").map((s) => s.id)))];
  if (!lidarIds.length) {
    put(target, el("p", {class: "muted", text: "This rig has no LiDAR."}));
    return;
  }
  const times = shown.map((v) => new Date(v.created_at).getTime());
  const span = Math.max(...times) - Math.min(...times);
  const byTime = span >= 1000;  // versions written within a second of each other are spread evenly instead
  put(target,
    el("p", {class: "hint", text: `Change of each LiDAR's pose in the base frame from v${shown[0].version}, the ` +
                                  "first version shown" + (items.length > shown.length ?
                                    ` (the newest ${shown.length} of ${items.length})` : "") +
                                  `; filled points are versions applied from a job. x: ${byTime ? "time" :
                                    "version (created within a second)"}.`}),
    ...lidarIds.map((lid) => {
      let ref = null;
      const points = [];
      shown.forEach((v, k) => {
        const pose = sensorPoses(docs[k]).get(lid);
        if (!pose) return;
        if (!ref) ref = pose;
        const c = poseChange(ref, pose);
        points.push({x: byTime ? times[k] : k, version: v.version, job: v.source_job_id, when: v.created_at, ...c});
      });
      return el("div", {class: "lidar-history", dataset: {lidarId: lid}}, el("h3", {class: "mono", text: lid}),
        el("div", {class: "charts"},
          lineChart(points, "rot_deg", `rotation from v${points[0].version} (°)`, 3, byTime),
          lineChart(points, "trans_m", `translation from v${points[0].version} (m)`, 4, byTime)));
    }));
}

function lineChart(points, key, title, digits, byTime) {
  const W = 560, H = 210, L = 58, R = 16, T = 26, B = 40;
  const xs = points.map((p) => p.x), ys = points.map((p) => p[key]);
  const x0 = Math.min(...xs), x1 = Math.max(...xs);
  const yMax = Math.max(...ys) > 0 ? Math.max(...ys) * 1.1 : 1;
  const sx = (x) => (x1 === x0 ? L + (W - L - R) / 2 : L + ((x - x0) / (x1 - x0)) * (W - L - R));
  const sy = (y) => T + (1 - y / yMax) * (H - T - B);
  const ticks = [0, 0.5, 1].map((f) => f * yMax);
  const label = (p) => (byTime ? when(p.when) : `v${p.version}`);
  return svg("svg", {class: "chart", width: W, height: H, viewBox: `0 0 ${W} ${H}`, dataset: {series: key},
                     role: "img", "aria-label": title},
    svg("text", {x: L, y: 16, text: title}),
    ticks.map((t) => [svg("line", {class: "grid", x1: L, x2: W - R, y1: sy(t), y2: sy(t)}),
                      svg("text", {x: L - 6, y: sy(t) + 4, "text-anchor": "end", text: fmt(t, digits)})]),
    svg("line", {class: "axis", x1: L, x2: L, y1: T, y2: H - B}),
    svg("line", {class: "axis", x1: L, x2: W - R, y1: H - B, y2: H - B}),
    svg("text", {x: L, y: H - B + 16, text: label(points[0])}),
    points.length > 1 ? svg("text", {x: W - R, y: H - B + 16, "text-anchor": "end",
                                     text: label(points[points.length - 1])}) : null,
    svg("polyline", {class: "series", points: points.map((p) => `${sx(p.x)},${sy(p[key])}`).join(" ")}),
    points.map((p) => svg("circle", {cx: sx(p.x), cy: sy(p[key]), r: 4, class: p.job ? "from-job" : null,
                                     dataset: {version: p.version, value: p[key]}},
      svg("title", {text: `v${p.version}, ${when(p.when)}${p.job ? `, job ${p.job}` : ""}: ` +
                          `${fmt(p.rot_deg, 3)}°, ${fmt(p.trans_m, 4)} m`}))));
}

// ---------------------------------------------------------------------------------------------------------------------
// Upload
// ---------------------------------------------------------------------------------------------------------------------

/** POST the file as the raw body of /v1/uploads with XMLHttpRequest (fetch reports no upload progress). */
function sendUpload(file, onProgress, onSent) {
  return new Promise((resolve, reject) => {
    const x = new XMLHttpRequest();
    x.open("POST", "/v1/uploads");
    x.setRequestHeader("Content-Type", "application/octet-stream");
    const key = apiKey();
    if (key) x.setRequestHeader("X-API-Key", key);
    const name = /^[\x20-\x7e]*$/.test(file.name) ? file.name : encodeURIComponent(file.name);
    x.setRequestHeader("X-Filename", name.slice(0, 1024));
    x.upload.addEventListener("progress", (ev) => onProgress(ev.loaded, ev.lengthComputable ? ev.total : file.size));
    x.upload.addEventListener("load", onSent);
    x.addEventListener("load", () => {
      if (x.status === 201) resolve(JSON.parse(x.responseText));
      else reject(new ApiError(x.status, parseProblem(x.status, x.statusText, x.responseText)));
    });
    x.addEventListener("error", () => reject(new ApiError(0, {title: "The upload failed",
                                                              detail: "the connection to the service broke off"})));
    x.addEventListener("abort", () => reject(new ApiError(0, {title: "The upload was aborted", detail: ""})));
    x.send(file);
  });
}

async function uploadPage(main) {
  const preset = new URLSearchParams(location.search).get("rig_id") || "";
  const rigs = await getJSON("/v1/rigs?limit=200");
  const fileIn = el("input", {id: "upload-file", type: "file", accept: ".mcap", required: true});
  const rigSel = el("select", {id: "upload-rig", required: true},
    el("option", {value: "", text: rigs.items.length ? "choose a rig" : "no rigs yet: create one below"}),
    rigs.items.map((r) => el("option", {value: r.id, selected: r.id === preset,
                                        text: `${r.id} (${r.name}, v${r.latest_version})`})));
  const versionIn = el("input", {id: "upload-rig-version", type: "number", min: "1", placeholder: "latest"});
  const framesIn = el("input", {id: "upload-max-frames", type: "number", min: "1", placeholder: "engine default"});
  const submit = el("button", {id: "upload-submit", type: "submit", class: "primary", text: "Upload and calibrate"});
  const bar = el("progress", {id: "upload-progress", max: "1", value: "0"});
  const status = el("span", {id: "upload-status", class: "pct"});
  const out = el("div", {id: "upload-result"});
  const mb = (n) => `${(n / 1048576).toFixed(1)} MB`;

  const form = el("form", {id: "upload-form", class: "stack", onsubmit: (ev) => { ev.preventDefault(); start(); }},
    el("label", {for: "upload-file", text: "MCAP log"}), fileIn,
    el("label", {for: "upload-rig", text: "Rig"}), rigSel,
    el("label", {for: "upload-rig-version", text: "Rig version"}), versionIn,
    el("label", {for: "upload-max-frames", text: "Frames at most"}), framesIn,
    el("span"), el("div", null, submit),
    el("span", {text: "Upload"}), el("div", null, bar, status));

  async function start() {
    const file = fileIn.files[0];
    if (!file || !rigSel.value) {
      put(out, problemBox({title: "Missing input", detail: "choose an MCAP file and a rig"}));
      return;
    }
    submit.disabled = true;
    put(out);
    bar.value = 0;
    delete bar.dataset.loaded;
    try {
      const up = await sendUpload(file, (loaded, total) => {
        bar.value = total ? loaded / total : 0;
        bar.dataset.loaded = String(loaded);
        bar.dataset.total = String(total);
        status.textContent = `${mb(loaded)} of ${mb(total)}`;
      }, () => { status.textContent = `${mb(file.size)} sent; the service is checking the log…`; });
      status.textContent = `upload ${up.id}: ${mb(up.size_bytes ?? file.size)}, checked; creating the job…`;
      const body = {upload_id: up.id, rig_id: rigSel.value};
      if (versionIn.value) body.rig_version = Number(versionIn.value);
      if (framesIn.value) body.max_frames = Number(framesIn.value);
      const job = await (await api("/v1/calibration-jobs", {method: "POST", json: body})).json();
      status.textContent = `job ${job.id} created`;
      location.assign(jobPath(job.id));
    } catch (e) {
      submit.disabled = false;
      report(out, e, start, "The log could not be submitted:");
    }
  }

  const newId = el("input", {id: "new-rig-id", placeholder: "e.g. van-042", pattern: "[a-z0-9][a-z0-9_\\-]{0,63}"});
  const newFile = el("input", {id: "new-rig-file", type: "file", accept: ".json,application/json"});
  const newOut = el("div", {id: "new-rig-result"});
  const createRig = async () => {
    const f = newFile.files[0];
    if (!f) { put(newOut, problemBox({title: "Missing input", detail: "choose a rig JSON file"})); return; }
    let rig;
    try { rig = JSON.parse(await f.text()); } catch (e) {
      put(newOut, problemBox({title: "Not JSON", detail: `${f.name}: ${e.message}`}));
      return;
    }
    try {
      const made = await (await api("/v1/rigs", {method: "POST", json: newId.value ? {id: newId.value, rig} : {rig}}))
        .json();
      rigSel.append(el("option", {value: made.rig_id, text: `${made.rig_id} (${made.name}, v${made.version})`}));
      rigSel.value = made.rig_id;
      put(newOut, el("div", {class: "notice", text: `Rig ${made.rig_id} created (version ${made.version}).`}));
    } catch (e) {
      report(newOut, e, createRig, "The rig could not be created:");
    }
  };

  put(main, el("h1", {text: "Upload a log"}),
    el("section", {class: "panel"}, el("p", {class: "hint", text: "The log is streamed to /v1/uploads, checked " +
      "whole by the service, then a calibration job is created with the rig's latest version (or the one given)."}),
      form, out),
    el("section", {class: "panel"}, el("details", {id: "new-rig"}, el("summary", {text: "New rig from a JSON file"}),
      el("div", {class: "stack"}, el("div", {class: "filters"}, el("label", {for: "new-rig-id", text: "Rig id"}), newId,
        el("label", {for: "new-rig-file", text: "Rig JSON"}), newFile,
        el("button", {id: "new-rig-create", type: "button", text: "Create rig", onclick: createRig}))), newOut)));
  main.dataset.loaded = "true";
}

// ---------------------------------------------------------------------------------------------------------------------
// Routing
// ---------------------------------------------------------------------------------------------------------------------

async function run(page, ...args) {
  const main = document.getElementById("main");
  delete main.dataset.loaded;
  try {
    await page(main, ...args);
  } catch (e) {
    report(main, e, () => run(page, ...args));
  }
}

function route() {
  const path = location.pathname.replace(/\/+$/, "") || "/ui";
  const routes = [
    [/^\/ui$/, jobsPage, "jobs"],
    [/^\/ui\/jobs\/([^/]+)$/, jobPage, "jobs"],
    [/^\/ui\/rigs$/, rigsPage, "rigs"],
    [/^\/ui\/rigs\/([^/]+)$/, rigPage, "rigs"],
    [/^\/ui\/upload$/, uploadPage, "upload"],
  ];
  showKeyState();
  for (const [re, page, nav] of routes) {
    const m = path.match(re);
    if (!m) continue;
    for (const a of document.querySelectorAll("nav a[data-nav]")) a.classList.toggle("current", a.dataset.nav === nav);
    document.title = `CalibBEV review — ${nav}`;
    run(page, ...m.slice(1).map(decodeURIComponent));
    return;
  }
  document.getElementById("main").replaceChildren(problemBox({title: "No such page",
                                                              detail: `the review page has nothing at ${path}`}));
}

document.addEventListener("DOMContentLoaded", route);

const ms = (x) => `${Math.round(1000 * x) >= 0 ? "+" : ""}${Math.round(1000 * x)} ms`;

// One camera's delay against its stamps (CameraDiagnostics.timing): "—" when not profiled, "!" when it is off.
function cameraDelay(t) {
  return t ? `${ms(t.delay_s)}${t.off ? " !" : ""}` : "—";
}

function cameraDelayTitle(t) {
  const others = t.others_s === null || t.others_s === undefined ? "" : `; the cameras' median ${ms(t.others_s)}`;
  return `plausible ${ms(t.plausible_s[0])} to ${ms(t.plausible_s[1])}${others}` +
    (t.off ? "; its stamps are off against the other cameras'" : "");
}

// The camera-delay profile of a move (EdgeAlignment.timing): which delay the result was solved with, and why.
function cameraTiming(t) {
  const basis = {
    stamps: "solved at the stamps",
    estimated: `stamps off: solved with the estimated delay ${ms(t.delay_s)}`,
    least_move: `delay not told from a translation along ${t.drive_axis || "the drive"}: solved at ${ms(t.delay_s)}, ` +
      "which keeps it at the prior's value",
  }[t.basis] || t.basis;
  return `${basis}; plausible ${ms(t.plausible_s[0])} to ${ms(t.plausible_s[1])}`;
}
