// The ricl-serve console: a client of the REST API and the query feed, nothing else.
// Views by URL hash: #/tasks, #/task/ID, #/live/ID, #/server. With API keys set, the key is
// asked for once, kept in sessionStorage, and sent in the Authorization header (over the
// feed's websocket, as a subprotocol: browsers set no other header there), never in a URL.
"use strict";

const KEY_STORAGE = "ricl-console-api-key";
const HISTORY_ROWS = 30;
const STRIP_FRAMES = 10;
const METRICS_REFRESH_MS = 2000;
const FEED_RETRY_MS = 2000;

const session = {
  key: sessionStorage.getItem(KEY_STORAGE) || "",
  keyPrompt: null, // the pending ask for a key, shared by every request that got a 401
  view: 0, // bumped on each navigation: late answers for an old view are dropped
  cleanups: [],
};

// ---- small DOM helpers (text only: task prompts and server messages are never HTML) ----

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs)) {
    if (name === "on") {
      for (const [event, handler] of Object.entries(value)) node.addEventListener(event, handler);
    } else if (value !== null && value !== undefined && value !== false) {
      node.setAttribute(name, value === true ? "" : String(value));
    }
  }
  for (const child of children.flat()) {
    if (child !== null && child !== undefined) {
      node.append(child instanceof Node ? child : document.createTextNode(String(child)));
    }
  }
  return node;
}

const main = () => document.getElementById("main");
const show = (...nodes) => main().replaceChildren(...nodes.flat().filter((n) => n !== null));
const fmt = (value, digits = 1) =>
  value === null || value === undefined ? "—" : Number(value).toFixed(digits);
const when = (seconds) => new Date(seconds * 1000).toLocaleTimeString();
const taskPath = (id) => `/v1/tasks/${encodeURIComponent(id)}`;
const ms = (seconds) => (seconds === null ? null : 1000 * seconds);

function showError(error) {
  if (error && error.name === "Stale") return;
  document.getElementById("error-text").textContent = error.message || String(error);
  document.getElementById("error").hidden = false;
}

function clearError() {
  document.getElementById("error").hidden = true;
}

// ---- the API, with the key ------------------------------------------------------------

class ApiError extends Error {
  constructor(status, detail) {
    super(`${status}: ${detail}`);
    this.status = status;
  }
}

function authHeaders() {
  return session.key ? { Authorization: `Api-Key ${session.key}` } : {};
}

function detailText(body, fallback) {
  if (body && typeof body.detail === "string") return body.detail;
  if (body && Array.isArray(body.detail)) {
    return body.detail.map((e) => `${(e.loc || []).join(".")}: ${e.msg}`).join("; ");
  }
  return fallback;
}

async function errorOf(response) {
  let body = null;
  try {
    body = await response.json();
  } catch (_) {
    // not JSON: the status text says it
  }
  return new ApiError(response.status, detailText(body, response.statusText));
}

async function api(path, options = {}) {
  const headers = { ...authHeaders(), ...(options.headers || {}) };
  const response = await fetch(path, { ...options, headers });
  if (response.status === 401) {
    await askForKey(session.key ? "The server refused that key." : "");
    return api(path, options);
  }
  if (!response.ok) throw await errorOf(response);
  return response;
}

const apiJson = async (path, options) => (await api(path, options)).json();

function askForKey(problem) {
  if (!session.keyPrompt) {
    session.keyPrompt = new Promise((resolve) => {
      const dialog = document.getElementById("key-dialog");
      const input = document.getElementById("key-input");
      const note = document.getElementById("key-problem");
      note.textContent = problem;
      note.hidden = !problem;
      input.value = "";
      document.getElementById("key-form").onsubmit = (event) => {
        event.preventDefault();
        session.key = input.value.trim();
        sessionStorage.setItem(KEY_STORAGE, session.key);
        document.getElementById("forget-key").hidden = false;
        dialog.close();
        session.keyPrompt = null;
        resolve();
      };
      dialog.showModal();
      input.focus();
    });
  }
  return session.keyPrompt;
}

// An image from an authorised request, shown through a blob URL (an <img src> cannot send
// the key). The previous blob of the same <img> is released.
async function loadImage(img, path) {
  const token = session.view;
  img.dataset.wanted = path; // a slower answer for an earlier path must not replace it
  const blob = await (await api(path)).blob();
  if (token !== session.view || img.dataset.wanted !== path) return null;
  if (img.dataset.blob) URL.revokeObjectURL(img.dataset.blob);
  const url = URL.createObjectURL(blob);
  img.dataset.blob = url;
  img.src = url;
  return img;
}

function guarded(token, action) {
  // Runs `action` only while the view that asked is still shown.
  if (token !== session.view) {
    const stale = new Error("stale view");
    stale.name = "Stale";
    throw stale;
  }
  return action();
}

// ---- navigation ------------------------------------------------------------------------

const VIEWS = [
  [/^#\/task\/([^/]+)$/, (id) => taskView(decodeURIComponent(id))],
  [/^#\/live\/([^/]+)$/, (id) => liveView(decodeURIComponent(id))],
  [/^#\/live$/, () => pickTaskView()],
  [/^#\/server$/, () => serverView()],
  [/^(#\/tasks)?$/, () => tasksView()],
];

function navigate() {
  session.view += 1;
  for (const cleanup of session.cleanups.splice(0)) cleanup();
  clearError();
  const hash = location.hash || "#/tasks";
  for (const link of document.querySelectorAll("header nav a")) {
    link.classList.toggle("current", hash.startsWith(link.getAttribute("href")));
  }
  main().replaceChildren(el("p", { class: "muted" }, "Loading…"));
  for (const [pattern, view] of VIEWS) {
    const match = hash.match(pattern);
    if (match) {
      view(...match.slice(1)).catch(showError);
      return;
    }
  }
  main().replaceChildren(el("p", { class: "problem" }, `No such view: ${hash}`));
}

// ---- tasks -----------------------------------------------------------------------------

async function tasksView() {
  const token = session.view;
  const { tasks } = await apiJson("/v1/tasks");
  guarded(token, () => show(
    el("h2", {}, "Tasks"),
    createTaskForm(),
    tasks.length
      ? el("table", { id: "tasks-table" },
        el("tr", {}, ["task", "prompt", "demos", "steps", "index", ""].map((h) => el("th", {}, h))),
        tasks.map(taskRow))
      : el("p", { class: "muted", id: "no-tasks" }, "No tasks yet: create one above."),
  ));
}

function createTaskForm() {
  const id = el("input", { type: "text", id: "new-task-id", required: true,
    pattern: "[a-z0-9][a-z0-9._\\-]{0,63}", placeholder: "pick-cube" });
  const prompt = el("input", { type: "text", id: "new-task-prompt", required: true,
    placeholder: "pick up the cube" });
  const description = el("input", { type: "text", id: "new-task-description" });
  const submit = async (event) => {
    event.preventDefault();
    try {
      await api(taskPath(id.value), {
        method: "PUT",
        headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ prompt: prompt.value, description: description.value }),
      });
      location.hash = `#/task/${encodeURIComponent(id.value)}`;
    } catch (error) {
      showError(error);
    }
  };
  return el("form", { class: "inline", id: "create-task", on: { submit } },
    el("label", {}, "task id", id), el("label", {}, "prompt", prompt),
    el("label", {}, "description", description),
    el("button", { type: "submit", id: "create-task-submit" }, "Create task"));
}

function taskRow(task) {
  const remove = async () => {
    if (!confirm(`Delete task ${task.task_id} and its ${task.num_demos} demos?`)) return;
    try {
      await api(taskPath(task.task_id), { method: "DELETE" });
      navigate();
    } catch (error) {
      showError(error);
    }
  };
  return el("tr", { "data-task": task.task_id },
    el("td", {}, el("a", { href: `#/task/${encodeURIComponent(task.task_id)}` }, task.task_id)),
    el("td", {}, task.prompt),
    el("td", { class: "num" }, task.num_demos),
    el("td", { class: "num" }, task.num_steps),
    el("td", {}, `${task.index.type}, ${task.index.rows} rows`),
    el("td", {},
      el("a", { href: `#/live/${encodeURIComponent(task.task_id)}` }, "live"), " ",
      el("button", { type: "button", class: "danger", on: { click: remove } }, "Delete")));
}

// ---- one task: demos, upload -----------------------------------------------------------

async function taskView(taskId) {
  const token = session.view;
  const task = await apiJson(taskPath(taskId));
  const demos = el("div", { id: "demos" });
  const summary = el("span", { id: "task-summary" });
  const refresh = () => refreshDemos(taskId, token, demos, summary);
  guarded(token, () => show(
    el("h2", {}, `Task ${task.task_id}`),
    el("p", {}, el("strong", {}, "prompt: "), task.prompt, " · ", summary, " · ",
      el("a", { href: `#/live/${encodeURIComponent(taskId)}`, id: "to-live" }, "live view")),
    task.description ? el("p", { class: "muted" }, task.description) : null,
    uploadSection(taskId, refresh),
    el("h3", {}, "Demos"),
    demos,
  ));
  await refresh();
}

// The demo list alone, so that the upload list (progress, refusals) stays on screen.
async function refreshDemos(taskId, token, container, summary) {
  const { demos } = await apiJson(`${taskPath(taskId)}/demos`);
  const steps = demos.reduce((sum, demo) => sum + demo.steps, 0);
  guarded(token, () => {
    summary.textContent = `${demos.length} demos, ${steps} steps`;
    container.replaceChildren(...(demos.length
      ? demos.map((demo) => demoBlock(taskId, demo, () => refreshDemos(taskId, token, container, summary)))
      : [el("p", { class: "muted", id: "no-demos" }, "No demos yet: upload .npz files above.")]));
  });
}

function demoBlock(taskId, demo, refresh) {
  const demoPath = `${taskPath(taskId)}/demos/${encodeURIComponent(demo.demo_id)}`;
  const strip = el("img", { class: "strip", alt: `frames of ${demo.demo_id}` });
  loadImage(strip, `${demoPath}/strip?camera=top&frames=${STRIP_FRAMES}&height=64`)
    .catch(showError);
  const remove = async () => {
    if (!confirm(`Delete ${demo.demo_id}?`)) return;
    try {
      await api(demoPath, { method: "DELETE" });
      await refresh();
    } catch (error) {
      showError(error);
    }
  };
  return el("div", { class: "demo", "data-demo": demo.demo_id },
    el("div", { class: "demo-head" },
      el("strong", {}, demo.demo_id),
      el("span", { class: "muted" }, `${demo.steps} steps · stored ${when(demo.created_at)}`),
      el("button", { type: "button", class: "danger", on: { click: remove } }, "Delete")),
    strip);
}

function uploadSection(taskId, refresh) {
  const files = el("input", { type: "file", id: "demo-files", multiple: true, accept: ".npz" });
  const list = el("ul", { id: "uploads" });
  const start = async (event) => {
    event.preventDefault();
    const chosen = [...files.files];
    if (!chosen.length) return showError(new Error("choose one or more .npz demo files first"));
    for (const file of chosen) {
      if (await uploadWithProgress(taskId, file, list)) await refresh().catch(showError);
    }
    files.value = "";
  };
  return el("section", {},
    el("form", { class: "inline", id: "upload-form", on: { submit: start } },
      el("label", {}, "demo files (.npz, as sim_client.collect writes them)", files),
      el("button", { type: "submit", id: "upload" }, "Upload")),
    list);
}

function randomKey() {
  // crypto.randomUUID exists only in secure contexts; getRandomValues everywhere.
  const bytes = crypto.getRandomValues(new Uint8Array(16));
  return [...bytes].map((b) => b.toString(16).padStart(2, "0")).join("");
}

// XMLHttpRequest, not fetch: only it reports upload progress. True once the demo is stored.
async function uploadWithProgress(taskId, file, list) {
  const bar = el("progress", { max: 1, value: 0 });
  const status = el("span", { class: "upload-status" }, "waiting");
  list.append(el("li", { "data-file": file.name }, el("span", {}, file.name), bar, status));
  const key = randomKey(); // one per file: a retry after a lost answer stores it once
  for (;;) {
    const xhr = await sendDemo(taskId, file, key, bar, status);
    if (xhr.status === 401) {
      await askForKey(session.key ? "The server refused that key." : "");
      continue;
    }
    if (xhr.status === 201) {
      const stored = JSON.parse(xhr.responseText);
      status.textContent = `stored as ${stored.demo_id} (${stored.steps} steps)`;
      status.className = "upload-status ok";
      return true;
    }
    let body = null;
    try {
      body = JSON.parse(xhr.responseText);
    } catch (_) {
      // not JSON
    }
    const detail = xhr.status ? detailText(body, xhr.statusText) : "the connection failed";
    status.textContent = `refused (${xhr.status || "network"}): ${detail}`;
    status.className = "upload-status problem";
    showError(new Error(`${file.name} was not stored: ${detail}`));
    return false;
  }
}

function sendDemo(taskId, file, key, bar, status) {
  return new Promise((resolve) => {
    const xhr = new XMLHttpRequest();
    xhr.open("POST", `${taskPath(taskId)}/demos`);
    for (const [name, value] of Object.entries(authHeaders())) xhr.setRequestHeader(name, value);
    xhr.setRequestHeader("Content-Type", "application/x-npz");
    xhr.setRequestHeader("Idempotency-Key", key);
    xhr.upload.onprogress = (event) => {
      if (!event.lengthComputable) return;
      bar.value = event.loaded / event.total;
      status.textContent = `${Math.round(100 * bar.value)} % sent`;
    };
    xhr.upload.onload = () => {
      bar.value = 1;
      status.textContent = "sent; the server is embedding its frames…";
    };
    xhr.onloadend = () => resolve(xhr);
    xhr.send(file);
  });
}

// ---- live: each query beside its neighbours --------------------------------------------

async function pickTaskView() {
  const token = session.view;
  const { tasks } = await apiJson("/v1/tasks");
  guarded(token, () => show(
    el("h2", {}, "Live: pick a task"),
    tasks.length
      ? el("ul", {}, tasks.map((t) => el("li", {},
        el("a", { href: `#/live/${encodeURIComponent(t.task_id)}` }, t.task_id), ` — ${t.prompt}`)))
      : el("p", { class: "muted" }, "No tasks yet."),
  ));
}

async function liveView(taskId) {
  const token = session.view;
  const [task, info] = await Promise.all([apiJson(taskPath(taskId)), apiJson("/v1/info")]);
  const live = {
    taskId,
    entries: [],
    selected: null,
    follow: true,
    query: el("img", { id: "query-image", alt: "query top image" }),
    queryCaption: el("figcaption", { id: "query-caption" }, "waiting for a query…"),
    neighbours: el("div", { class: "frames", id: "neighbours" }),
    stats: el("dl", { class: "stats", id: "query-stats" }),
    latency: el("div", { id: "latency" }),
    history: el("tbody", { id: "history" }),
    status: el("span", { id: "feed-status", class: "muted" }, "connecting…"),
  };
  const follow = el("input", { type: "checkbox", id: "follow", checked: true,
    on: { change: (event) => { live.follow = event.target.checked; } } });
  guarded(token, () => show(
    el("h2", {}, `Live: ${task.task_id} `, live.status),
    el("p", { class: "muted" }, `policy ${info.policy}, ${task.num_demos} demos, ` +
      `${task.num_steps} steps indexed · `,
    el("label", {}, follow, " follow the newest query")),
    el("div", { class: "frames" },
      el("figure", { class: "query" }, live.query, live.queryCaption), live.neighbours),
    el("h3", {}, "Query"), live.stats,
    el("h3", {}, "Latency (server_timing)"), live.latency,
    el("h3", {}, "Recent queries"),
    el("table", {}, el("thead", {}, el("tr", {},
      ["#", "time", "transport", "nearest", "distance", "infer ms"].map((h) => el("th", {}, h)))),
    live.history),
  ));
  openFeed(live, token, 0);
}

function base64url(text) {
  const bytes = new TextEncoder().encode(text);
  return btoa(String.fromCharCode(...bytes)).replace(/\+/g, "-").replace(/\//g, "_")
    .replace(/=+$/, "");
}

function openFeed(live, token, after) {
  if (token !== session.view) return;
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  const url = `${scheme}//${location.host}${taskPath(live.taskId)}/queries/feed?after=${after}`;
  const protocols = ["ricl.console"];
  if (session.key) protocols.push(`ricl.api-key.${base64url(session.key)}`);
  const socket = new WebSocket(url, protocols);
  let closing = false;
  session.cleanups.push(() => { closing = true; socket.close(); });
  socket.onopen = () => { live.status.textContent = "live"; live.status.className = "ok"; };
  socket.onmessage = (message) => addEntries(live, JSON.parse(message.data).queries);
  socket.onclose = () => {
    if (closing || token !== session.view) return;
    live.status.textContent = "feed closed; reconnecting…";
    live.status.className = "problem";
    const last = live.entries.length ? live.entries[live.entries.length - 1].query_id : after;
    // A refused handshake shows no status in a browser: ask the REST API why.
    setTimeout(() => api(taskPath(live.taskId))
      .then(() => openFeed(live, token, last))
      .catch(showError), FEED_RETRY_MS);
  };
}

// The first frame may carry the whole log: only the newest is shown (its five images).
function addEntries(live, entries) {
  if (!entries.length) return;
  live.entries.push(...entries);
  live.entries.splice(0, Math.max(0, live.entries.length - HISTORY_ROWS));
  const newest = entries[entries.length - 1];
  const follow = live.follow || live.selected === null;
  if (follow) live.selected = newest.query_id;
  renderHistory(live);
  if (follow) showEntry(live, newest);
}

function renderHistory(live) {
  live.history.replaceChildren(...[...live.entries].reverse().map((entry) => {
    const nearest = entry.neighbours[0];
    const row = el("tr", {
      class: `clickable${entry.query_id === live.selected ? " selected" : ""}`,
      "data-query": entry.query_id,
      on: { click: () => { live.selected = entry.query_id; renderHistory(live); showEntry(live, entry); } },
    },
    el("td", { class: "num" }, entry.query_id), el("td", {}, when(entry.time)),
    el("td", {}, entry.transport),
    el("td", {}, nearest ? `${nearest.demo_id} step ${nearest.step}` : "—"),
    el("td", { class: "num" }, nearest ? fmt(nearest.distance, 2) : "—"),
    el("td", { class: "num" }, fmt(entry.server_timing.infer_ms)));
    return row;
  }));
}

function showEntry(live, entry) {
  loadImage(live.query, entry.top_image).catch(showError);
  live.queryCaption.textContent = `query #${entry.query_id} · ${entry.transport} · ` +
    when(entry.time);
  live.neighbours.replaceChildren(...entry.neighbours.slice(0, 4).map((n, rank) => {
    const img = el("img", { alt: `${n.demo_id} step ${n.step}` });
    loadImage(img, `${taskPath(live.taskId)}/demos/${encodeURIComponent(n.demo_id)}` +
      `/frames/${n.step}?camera=top`).catch(showError);
    return el("figure", { class: "neighbour", "data-rank": rank },
      img, el("figcaption", {}, `${rank + 1}. ${n.demo_id} step ${n.step}`, el("br"),
        `d = ${fmt(n.distance, 2)}`));
  }));
  const weight = entry.interpolation_weight;
  const rows = [
    ["interpolation weight", weight === undefined ? `none (${entry.policy || "this policy"} ` +
      "interpolates nothing)" : fmt(weight, 3)],
    ["policy", entry.policy],
    ["action head", entry.action_head],
    ["action tokens", entry.action_tokens],
    ["decoded", entry.decode_ok === undefined ? undefined
      : (entry.decode_ok ? "ok" : `failed: ${entry.decode_problem}`)],
    ["differs from neighbour", entry.differs_from_neighbour === undefined ? undefined
      : fmt(entry.differs_from_neighbour, 3)],
    ["warnings", entry.warnings ? entry.warnings.join("; ") : undefined],
  ].filter(([, value]) => value !== undefined && value !== null);
  live.stats.replaceChildren(...rows.flatMap(([name, value]) =>
    [el("dt", {}, name), el("dd", { "data-stat": name }, value)]));
  live.latency.replaceChildren(latencyBar(entry.server_timing));
}

const STAGES = [["queue", "queue_ms"], ["encode", "encode_ms"], ["retrieval", "retrieval_ms"],
  ["policy", "policy_ms"]];

// Widths through the CSSOM: the page's Content-Security-Policy refuses style attributes.
function latencyBar(timing) {
  const total = STAGES.reduce((sum, [, key]) => sum + (timing[key] || 0), 0) || 1;
  const bar = el("div", { class: "latency" }, STAGES.map(([name, key]) => {
    const part = el("span", { class: name, title: `${name} ${fmt(timing[key], 2)} ms` });
    part.style.width = `${(100 * (timing[key] || 0)) / total}%`;
    return part;
  }));
  const legend = el("div", { class: "legend" },
    STAGES.map(([name, key]) => el("span", {}, el("i", { class: name }),
      `${name} ${fmt(timing[key], 2)} ms`)),
    el("span", { id: "infer-ms" }, `infer ${fmt(timing.infer_ms, 1)} ms`),
    el("span", {}, `batch of ${timing.batch_size}`),
    timing.prev_total_ms === undefined ? null
      : el("span", {}, `previous round trip ${fmt(timing.prev_total_ms)} ms`));
  return el("div", {}, bar, legend);
}

// ---- server: info and metrics ----------------------------------------------------------

// Prometheus text exposition: [{name, labels, value}] (comments and blank lines skipped).
function parseMetrics(text) {
  const samples = [];
  for (const line of text.split("\n")) {
    const match = line.match(/^([a-zA-Z_:][\w:]*)(?:\{(.*)\})?\s+(\S+)/);
    if (!match || line.startsWith("#")) continue;
    const labels = {};
    for (const pair of (match[2] || "").matchAll(/(\w+)="((?:[^"\\]|\\.)*)"/g)) {
      labels[pair[1]] = pair[2];
    }
    samples.push({ name: match[1], labels, value: Number(match[3]) });
  }
  return samples;
}

// histogram_quantile as Prometheus computes it: linear within the bucket holding the rank.
function quantile(buckets, q) {
  const sorted = [...buckets].sort((a, b) => a.le - b.le);
  const total = sorted.length ? sorted[sorted.length - 1].count : 0;
  if (!total) return null;
  const rank = q * total;
  let lower = 0;
  let below = 0;
  for (const { le, count } of sorted) {
    if (count >= rank) {
      if (!Number.isFinite(le)) return lower; // past the last finite bucket: at least that
      return lower + ((le - lower) * (rank - below)) / Math.max(count - below, 1e-9);
    }
    lower = le;
    below = count;
  }
  return lower;
}

function histogram(samples, name, labels = {}) {
  const matches = (s) => Object.entries(labels).every(([k, v]) => s.labels[k] === v);
  const buckets = samples.filter((s) => s.name === `${name}_bucket` && matches(s))
    .map((s) => ({ le: s.labels.le === "+Inf" ? Infinity : Number(s.labels.le), count: s.value }));
  const sum = samples.filter((s) => s.name === `${name}_sum` && matches(s))
    .reduce((a, s) => a + s.value, 0);
  const count = samples.filter((s) => s.name === `${name}_count` && matches(s))
    .reduce((a, s) => a + s.value, 0);
  return { buckets, sum, count };
}

const gauge = (samples, name) => {
  const found = samples.find((s) => s.name === name);
  return found ? found.value : null;
};

async function serverView() {
  const token = session.view;
  const info = await apiJson("/v1/info");
  const metricsCard = el("div", { class: "card", id: "metrics" }, el("p", {}, "Loading…"));
  guarded(token, () => show(
    el("h2", {}, "Server"),
    el("div", { class: "cards" }, infoCard(info), batchingCard(info), metricsCard)));
  const refresh = async () => {
    const text = await (await api("/metrics")).text();
    guarded(token, () => metricsCard.replaceChildren(...metricsContent(parseMetrics(text))));
  };
  await refresh();
  const timer = setInterval(() => refresh().catch(showError), METRICS_REFRESH_MS);
  session.cleanups.push(() => clearInterval(timer));
}

function definitions(pairs) {
  return el("dl", { class: "stats" }, pairs.filter(([, v]) => v !== undefined && v !== null)
    .flatMap(([name, value]) => [el("dt", {}, name), el("dd", { "data-info": name }, value)]));
}

function infoCard(info) {
  return el("div", { class: "card", id: "server-info" }, el("h3", {}, "Policy"), definitions([
    ["policy", info.policy],
    ["checkpoint", info.checkpoint || "none (no network)"],
    ["retrieval encoder", info.encoder],
    ["image size", info.image_size],
    ["action head", info.action_head],
    ["interpolation λ", info.interpolation_lambda],
    ["joints hidden", info.hide_joints === undefined ? undefined : String(info.hide_joints)],
    ["neighbours", info.num_neighbours],
    ["horizon", info.horizon],
    ["version", info.version],
    ["API keys", info.auth ? "required" : "off"],
  ]));
}

function batchingCard(info) {
  const b = info.batching || {};
  return el("div", { class: "card", id: "server-batching" }, el("h3", {}, "Batching"), definitions([
    ["max batch", b.max_batch],
    ["batch window", b.batch_window_ms === undefined ? undefined : `${b.batch_window_ms} ms`],
    ["inference workers", b.inference_workers],
    ["torch threads", b.torch_threads],
    ["max queue", b.max_queue],
    ["query log", info.query_log ? `${info.query_log} per task` : "off"],
  ]));
}

function metricsContent(samples) {
  const transports = [...new Set(samples.filter((s) => s.name === "ricl_infer_seconds_count")
    .map((s) => s.labels.transport))];
  const rows = transports.map((transport) => {
    const h = histogram(samples, "ricl_infer_seconds", { transport });
    return el("tr", { "data-transport": transport }, el("td", {}, transport),
      el("td", { class: "num" }, h.count),
      el("td", { class: "num" }, fmt(ms(quantile(h.buckets, 0.5)))),
      el("td", { class: "num" }, fmt(ms(quantile(h.buckets, 0.99)))),
      el("td", { class: "num" }, fmt(h.count ? ms(h.sum / h.count) : null)));
  });
  const batches = histogram(samples, "ricl_batch_size");
  return [
    el("h3", {}, "Inference latency (server side)"),
    rows.length
      ? el("table", { id: "latency-table" }, el("tr", {},
        ["transport", "queries", "p50 ms", "p99 ms", "mean ms"].map((h) => el("th", {}, h))), rows)
      : el("p", { class: "muted" }, "No queries answered yet."),
    el("p", { class: "muted" }, "p50/p99 estimated from the ricl_infer_seconds histogram's " +
      "buckets, as Prometheus's histogram_quantile does."),
    definitions([
      ["batches", batches.count],
      ["mean batch size", batches.count ? fmt(batches.sum / batches.count, 2) : "—"],
      ["queue depth", gauge(samples, "ricl_queue_depth")],
      ["batches running", gauge(samples, "ricl_batches_running")],
      ["websocket connections", gauge(samples, "ricl_websocket_connections")],
      ["tasks", gauge(samples, "ricl_tasks")],
      ["demos", gauge(samples, "ricl_demos")],
    ]),
  ];
}

// ---- start -----------------------------------------------------------------------------

document.getElementById("error-close").addEventListener("click", clearError);
document.getElementById("forget-key").hidden = !session.key;
document.getElementById("forget-key").addEventListener("click", () => {
  sessionStorage.removeItem(KEY_STORAGE);
  session.key = "";
  document.getElementById("forget-key").hidden = true;
  navigate();
});
window.addEventListener("hashchange", navigate);
navigate();
