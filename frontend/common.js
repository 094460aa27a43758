// Shared page furniture: the model banner, skill-code chips, a step of an episode, the probes.
// Every piece of server or user text goes in through textContent (never innerHTML).
import { getJSON, postJSON } from "./api.js";
import { el, safeUrl, stepLabel } from "./dom.js";
import { frameButton } from "./frames.js";

export const PALETTE_SIZE = 20;

// `agent`: the name of an agent other than the page's first, whose codebook is its own: its chips are
// square, so its code 3 is never read as the first agent's code 3.
export function chip(code, { forced = false, title = null, agent = null } = {}) {
  if (code === null || code === undefined) return el("span", { class: "chip none", text: "-", title: title || "no code" });
  const n = Number(code);
  const cls = `chip code-${((n % PALETTE_SIZE) + PALETTE_SIZE) % PALETTE_SIZE}${forced ? " forced" : ""}` +
    (agent ? " other-codebook" : "");
  const whose = agent ? ` of agent ${agent} (its own codebook)` : "";
  return el("span", { class: cls, text: String(n), title: title || `skill code ${n}${whose}${forced ? " (forced)" : ""}` });
}

export function showError(box, err) {
  box.textContent = err ? (err.message || String(err)) : "";
}

export function formatDate(value) {
  if (!value) return "";
  const date = new Date(value);
  return Number.isNaN(date.getTime()) ? String(value) : date.toLocaleString();
}

export function formatSeconds(value) {
  return value === null || value === undefined ? "" : Number(value).toFixed(1);
}


export function outcomeText(episode) {
  if (episode.success === true) return "success";
  if (episode.success === false || episode.status === "failed") {
    return `failure: ${episode.failure || (episode.status === "failed" ? "the episode failed" : "task not completed")}`;
  }
  return episode.status || "";
}

export function outcomeClass(episode) {
  if (episode.success === true) return "success";
  if (episode.success === false || episode.status === "failed") return "failure";
  return "";
}

// The banner's text-encoder tag: which encoder the agent reads, and whether its words mean anything.
function encoderLabel(text) {
  const source = String(text.weights ?? text.source ?? "");  // docs/api.md: weights; older servers: source
  const name = text.name || "text encoder";
  if (!source) return { text: `${name}: weights unknown`, warn: true };
  if (source.startsWith("random")) return { text: `random ${name} text tower (its words carry no meaning)`, warn: true };
  if (source.startsWith("package:")) return { text: `text encoder: ${name} (pretrained)`, warn: false, title: source.slice(8) };
  if (source.startsWith("hf-cache:")) return { text: `text encoder: ${name} (pretrained, ${source.slice(9)})`, warn: false };
  if (source.startsWith("file:")) return { text: `text encoder: ${name} (pretrained, local file)`, warn: false, title: source.slice(5) };
  return { text: `text encoder: ${name} (${source})`, warn: false };
}

let healthPromise = null;

// GET /health once per page; fills the banner and returns the health JSON (null when unreachable).
export function loadHealth() {
  if (!healthPromise) {
    const banner = document.getElementById("banner");
    healthPromise = getJSON("/health").then((health) => {
      if (banner) renderBanner(banner, health);
      const viewer = document.getElementById("viewer-link");
      if (viewer && health.viewer_url) {  // the nav's link to the 3D viewer, where the server runs one
        viewer.href = health.viewer_url;
        viewer.hidden = false;
      }
      return health;
    }).catch((err) => {
      if (banner) banner.replaceChildren(el("span", { class: "tag error", text: `server: ${err.message}` }));
      return null;
    });
  }
  return healthPromise;
}

// The server's agents (GET /agents), default first; [] when the list cannot be had.
let agentsPromise = null;
export function loadAgents() {
  if (!agentsPromise) agentsPromise = getJSON("/agents").catch(() => []);
  return agentsPromise;
}

function agentLabel(agent) {
  const trained = agent.trained ? `${agent.trained_steps} steps` : "untrained";
  const words = (agent.text_encoder && agent.text_encoder.name) || "text encoder unknown";
  const level = agent.bottom_level_name ? `${agent.bottom_level_name}, ` : "";
  return `${agent.name} (${level}${agent.config}, ${trained}, ${words})${agent.default ? ", default" : ""}`;
}

// Fill `select` with the agents and show its `label` only when there are several (one agent:
// nothing to choose). `chosen`: the name to select first (a link's), else the default.
export async function agentPicker(select, label, chosen = null) {
  const agents = await loadAgents();
  select.replaceChildren(...agents.map((agent) => el("option", { value: agent.name, text: agentLabel(agent) })));
  if (chosen && agents.some((agent) => agent.name === chosen)) select.value = chosen;
  label.classList.toggle("hidden", agents.length < 2);
  return agents;
}

// `&agent=NAME` for the API when the page's picker offers a choice, else "" (every run's uses).
export function agentQuery(select) {
  return select && select.options.length > 1 && select.value ? `&agent=${encodeURIComponent(select.value)}` : "";
}

function renderBanner(banner, health) {
  const model = health.model || {};
  const tags = [el("span", { class: "tag", text: `model: ${model.config || "unknown"}` })];
  if (model.bottom_level_name) {
    const cm = model.action_resolution_m != null ? `, ${(100 * model.action_resolution_m).toFixed(1)} cm cells` : "";
    tags.push(el("span", { class: "tag", text: `bottom level: ${model.bottom_level_name}${cm}`,
      title: "the design that turns the observation, the words and the skill code into the next keyframe" }));
  }
  if (Array.isArray(health.agents) && health.agents.length > 1) {
    tags.unshift(el("span", { class: "tag", text: `${health.agents.length} agents: ${health.agents.join(", ")}`,
      title: "this server serves several agents; the banner describes the default one" }));
  }
  if (model.trained === false) {
    tags.push(el("span", { class: "tag warning", text: "untrained agent", title: model.source || "" }));
  } else {
    const steps = model.trained_steps != null ? ` (${model.trained_steps} steps)` : "";
    const d = model.decoding || {};
    const readout = (d.readout ? ` | ${d.readout} readout` : "") +
      (d.grasp_axis ? ` | grasp-axis prior ${d.grasp_axis} m` : "") +
      (d.no_op_radius ? ` | no-op radius ${d.no_op_radius} m` : "");
    tags.push(el("span", { class: "tag", text: `trained${steps}`, title: `${model.source || ""}${readout}` }));
  }
  const text = model.text_encoder || {};
  const weights = encoderLabel(text);
  tags.push(el("span", {
    class: weights.warn ? "tag warning" : "tag", text: weights.text,
    title: [text.name, weights.title, text.features && `${text.features} features`,
            text.weights_sha256 && `weights sha256 ${text.weights_sha256.slice(0, 12)}...`,
            text.fingerprint && `fingerprint ${text.fingerprint}`].filter(Boolean).join(" | "),
  }));
  if (model.codebook_size != null) tags.push(el("span", { class: "tag", text: `${model.codebook_size} skill codes` }));
  const success = model.success || {};
  const rules = { ignored: "collisions ignored, the paper's rule", predicted: "its own collision flag" };
  const reported = Object.values(success).map((r) => `${(100 * r.mean).toFixed(1)}% (${rules[r.collisions] || r.collisions})`);
  if (reported.length) {
    tags.push(el("span", { class: "tag", text: `report seeds: ${reported.join(" / ")}`,
      title: "success on the report seeds no choice ever saw, under each rule for the collision flag (the model card)" }));
  }
  if (health.database && health.database.kind) tags.push(el("span", { class: "tag", text: `db: ${health.database.kind}` }));
  if (health.workers != null) {
    tags.push(el("span", { id: "queue-badge", class: "tag", text: queueText(health.workers, health.queued),
      title: "this server's simulator workers and its queue (kept up to date)" }));
  }
  banner.replaceChildren(...tags);
}

function queueText(workers, queued) {
  return `workers: ${workers}, queued: ${queued ?? 0}`;
}

// Watch the skill log (GET /events): the banner's queue badge follows it, and `onChange(activity,
// previous)` runs on every change (episodes, running, queued, steps logged), for pages that list them.
export function watchActivity(onChange = null) {
  let previous = null;
  const source = new EventSource("/events");
  source.addEventListener("activity", (event) => {
    let activity;
    try { activity = JSON.parse(event.data); } catch { return; }
    const badge = document.getElementById("queue-badge");
    if (badge) badge.textContent = queueText(activity.workers, activity.server_queued);
    if (onChange && previous !== null) onChange(activity, previous);
    previous = activity;
  });
  return source;
}

// The step t of a list of steps, marked and scrolled to (a link's `&t=`); false when it is not there.
export function selectStep(list, t) {
  let found = false;
  for (const item of list.querySelectorAll(".step[data-t]")) {
    const here = item.dataset.t === String(t);
    item.classList.toggle("selected", here);
    if (here) { item.scrollIntoView({ block: "nearest" }); found = true; }
  }
  return found;
}

// Step through an episode's steps with the arrow keys (left: the one before, right: the next), as
// the reader looks at a film, unless a text field has the keyboard. `show(t)` shows step t.
export function arrowKeysStep(list, show) {
  document.addEventListener("keydown", (event) => {
    if (event.defaultPrevented || event.altKey || event.ctrlKey || event.metaKey) return;
    if (!["ArrowLeft", "ArrowRight"].includes(event.key)) return;
    const tag = (document.activeElement && document.activeElement.tagName) || "";
    if (["INPUT", "TEXTAREA", "SELECT"].includes(tag)) return;
    const items = [...list.querySelectorAll(".step[data-t]")];
    if (!items.length) return;
    const at = items.findIndex((item) => item.classList.contains("selected"));
    const next = at < 0 ? 0 : Math.max(0, Math.min(items.length - 1, at + (event.key === "ArrowRight" ? 1 : -1)));
    event.preventDefault();
    show(Number(items[next].dataset.t));
  });
}

// A timeline chip that opens its step when clicked.
export function stepChip(chipElement, t, show) {
  chipElement.classList.add("clickable");
  chipElement.dataset.t = String(t);
  chipElement.title = `${chipElement.title ? `${chipElement.title}; ` : ""}click: show ${stepLabel(t)}`;
  chipElement.addEventListener("click", () => show(t));
  return chipElement;
}

// The step named by the page's URL (`?episode=ID&t=T`, `&view=3d`: its 3D view too), or null.
export function linkedStep() {
  const params = new URLSearchParams(location.search);
  const t = params.get("t");
  return t !== null && /^\d+$/.test(t) ? { t: Number(t), view3d: params.get("view") === "3d" } : null;
}

// This tab's own view in the 3D viewer: sessionStorage is per tab and survives a reload, so
// "open in 3D" here never changes what another tab shows.
export function tabView() {
  let view = sessionStorage.getItem("experact-viewer-view");
  if (!view) {
    view = `tab-${Date.now().toString(36)}-${Math.random().toString(36).slice(2, 10)}`;
    sessionStorage.setItem("experact-viewer-view", view);
  }
  return view;
}

// "open in 3D": POST /viewer/show into this tab's view and point the iframe at its URL.
export async function openInViewer(iframe, errorBox, episodeId, t) {
  showError(errorBox, null);
  try {
    const answer = await postJSON("/viewer/show", { episode_id: episodeId, t, view: tabView() });
    const url = safeUrl(answer && answer.viewer_url);
    if (!url) throw new Error("the server gave no viewer URL");
    iframe.classList.remove("hidden");
    if (iframe.src !== url) iframe.src = url;
    iframe.scrollIntoView({ behavior: "smooth", block: "nearest" });
  } catch (err) {
    showError(errorBox, err);
  }
}

// One step of an episode: frame, code chip, gripper, target, confidences, "open in 3D".
// `onOpen3d(t)` is called when the button is pressed.
// `episodeId`: the step's /predict body can be downloaded, and a curl line that posts it copied.
export function stepItem(step, onOpen3d, onProbe = null, episodeId = null) {
  const forced = Boolean(step.forced);
  const action = step.action || {};
  const open = action.gripper_open;
  const confText = Object.entries(step.confidences || {})
    .map(([head, value]) => `${head} ${typeof value === "number" ? value.toFixed(2) : value}`).join(" | ");
  const position = Array.isArray(action.position) ? action.position.map((v) => Number(v).toFixed(3)).join(", ") : null;
  return el("li", { class: "step", dataset: { t: String(step.t) } },
    frameButton(step.frame_urls, step.frame_url, `before step ${step.t}`),
    el("div", {},
      el("div", { class: "meta" },
        el("span", { class: "t", text: stepLabel(step.t) }),
        chip(step.skill_code, { forced }),
        forced ? el("span", { class: "muted", text: "forced" }) : null,
        open === undefined || open === null ? null
          : el("span", { class: `gripper ${open ? "open" : "closed"}`, text: `gripper ${open ? "open" : "closed"}` }),
        step.phase ? el("span", { class: "muted", text: String(step.phase) }) : null,
        el("button", { type: "button", class: "small secondary", text: "open in 3D", onclick: () => onOpen3d(step.t) }),
        onProbe ? el("button", { type: "button", class: "small secondary probe-button", text: "what if / words",
          title: "replay the episode to this step, force every skill code and vary every word",
          onclick: () => onProbe(step.t) }) : null,
        episodeId !== null ? el("a", { class: "small step-link", text: "link", title: "a link to this step",
          href: `${location.pathname}?episode=${encodeURIComponent(episodeId)}&t=${encodeURIComponent(step.t)}` }) : null,
        episodeId !== null ? requestLinks(episodeId, step.t) : null),
      position ? el("div", { class: "conf", text: `target (${position})${action.ignore_collisions ? ", ignoring collisions" : ""}` }) : null,
      confText ? el("div", { class: "conf", text: `confidence: ${confText}` }) : null,
    ));
}

function requestLinks(episodeId, t) {
  const file = `episode-${episodeId}-step-${t}.json`;
  const curl = `curl -X POST ${location.origin}/predict -H 'Content-Type: application/json' --data @${file}`;
  const copy = el("button", { type: "button", class: "small secondary", text: "copy as curl",
    title: `download the body, then run: ${curl}` });
  copy.addEventListener("click", async () => {
    try {
      await navigator.clipboard.writeText(curl);
      copy.textContent = "copied";
    } catch {
      copy.textContent = "select the line in the tooltip";  // no clipboard (plain http off localhost)
    }
  });
  return el("span", { class: "request-links" },
    el("a", { href: `/episodes/${encodeURIComponent(episodeId)}/steps/${encodeURIComponent(t)}/request`,
      download: file, class: "small", text: "/predict body", title: "this step as a ready POST /predict body (replayed: seconds)" }),
    copy);
}

// A horizontal bar for a value in [0, max]: people compare lengths faster than digits.
function bar(value, max, text) {
  const width = max > 0 ? Math.min(100, (100 * value) / max) : 0;
  return el("div", { class: "bar-cell" }, el("span", { class: "bar", style: `width: ${width.toFixed(1)}%` }),
    el("span", { class: "bar-text", text }));
}

function deltaCells(row, maxTranslation, maxRotation) {
  return [
    el("td", {}, bar(row.translation_m, maxTranslation, `${(100 * row.translation_m).toFixed(1)} cm`)),
    el("td", {}, bar(row.rotation_deg, maxRotation, `${row.rotation_deg.toFixed(0)} deg`)),
    el("td", { text: row.gripper_flip ? "flips" : "" }),
  ];
}

// The answer of POST /episodes/{id}/steps/{t}/probe as two tables: every code forced, every word varied.
export function probeView(probe) {
  const replay = probe.replay || {};
  const replayText = replay.matches_log === true ? "the replay reproduced the logged camera image exactly"
    : replay.matches_log === false ? `the replay differs from the log (mean ${replay.mean_abs_difference.toFixed(2)} of 255 per pixel)`
      : "no logged image to compare the replay with";
  const parts = [el("h3", { text: `${stepLabel(probe.t)[0].toUpperCase()}${stepLabel(probe.t).slice(1)}: what the agent would do` }),
    el("p", { class: "muted", text: replayText })];
  const whatIf = probe.what_if;
  if (whatIf) {
    const own = whatIf.own.code;
    const maxT = Math.max(0.01, ...whatIf.codes.map((r) => r.translation_m));
    const maxR = Math.max(1, ...whatIf.codes.map((r) => r.rotation_deg));
    parts.push(el("h4", { text: "What if skill k: each skill code forced in turn (the agent acts on it as if it had chosen it)" }),
      whatIf.reading ? el("p", { class: "reading", text: whatIf.reading }) : null,
      whereLine(whatIf.own),
      el("div", { class: "table-scroll" }, el("table", { class: "data probe-codes" },
        el("thead", {}, el("tr", {}, ...["code", "translation change", "rotation change", "gripper", "move", "ends nearest"]
          .map((h) => el("th", { text: h })))),
        el("tbody", {}, ...whatIf.codes.map((row) => el("tr", { class: row.code === own ? "selected" : null },
          el("td", {}, chip(row.code), row.code === own ? " agent's own" : ""), ...deltaCells(row, maxT, maxR),
          el("td", { text: row.move ?? "" }), el("td", { text: row.nearest ?? "" })))))));
  }
  const words = probe.words;
  if (words) {
    const maxT = Math.max(0.01, ...words.variants.map((r) => r.translation_m));
    const maxR = Math.max(1, ...words.variants.map((r) => r.rotation_deg));
    parts.push(el("h4", { text: "Words: each left out or swapped for one of its kind" }),
      words.reading ? el("p", { class: "reading", text: words.reading }) : null,
      el("p", { class: "muted" }, ...(words.code === null || words.code === undefined
        ? ["no skill level"] : ["original code ", chip(words.code)]), ` for "${words.instruction}"`),
      whatIf ? null : whereLine(words),
      el("div", { class: "table-scroll" }, el("table", { class: "data probe-words" },
        el("thead", {}, el("tr", {}, ...["word", "change", "code", "translation change", "rotation change", "gripper", "move",
          "ends nearest"].map((h) => el("th", { text: h })))),
        el("tbody", {}, ...words.variants.map((row) => el("tr", { class: row.code_changed ? "selected" : null },
          el("td", { text: row.word }), el("td", { text: row.change }), el("td", {}, chip(row.code)),
          ...deltaCells(row, maxT, maxR), el("td", { text: row.move ?? "" }), el("td", { text: row.nearest ?? "" })))))));
  }
  return parts.filter((part) => part);  // replaceChildren would write a null as the text "null"
}

// For a view that a reader's actions reload: each call starts a request and returns its check, true
// until a later call starts another (an answer that arrives after a newer request is dropped, not drawn).
export function latestOnly() {
  let newest = 0;
  return () => {
    const mine = ++newest;
    return () => mine === newest;
  };
}

// Where the agent's own action ends, and where the gripper was before it.
function whereLine(own) {
  if (!own || !own.nearest) return null;
  return el("p", { class: "muted", text: `the agent's own action ends nearest ${own.nearest}` +
    (own.nearest_before ? `; the gripper was nearest ${own.nearest_before}` : "") });
}

// A probe replays the episode (seconds, longer for later steps): only the latest probe draws,
// and clearing the box (another episode shown) drops the one pending.
const probeTurn = latestOnly();

export function clearProbe(box) {
  probeTurn();
  box.replaceChildren();
  box.classList.add("hidden");
}

export async function probeStep(box, errorBox, episodeId, t) {
  const isCurrent = probeTurn();
  showError(errorBox, null);
  box.classList.remove("hidden");
  box.replaceChildren(el("p", { class: "muted", text: `Replaying episode #${episodeId} to ${stepLabel(t)} and probing it...` }));
  box.scrollIntoView({ block: "start" });  // the answer shows where the reader looks, not pages below
  try {
    const probe = await postJSON(`/episodes/${encodeURIComponent(episodeId)}/steps/${encodeURIComponent(t)}/probe`, {});
    if (!isCurrent()) return;
    box.replaceChildren(...probeView(probe));
    box.scrollIntoView({ block: "start" });
  } catch (err) {
    if (!isCurrent()) return;
    box.replaceChildren();
    showError(errorBox, err);
  }
}
