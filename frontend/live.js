// Live page: start an episode (POST /episodes), stream its steps (GET /episodes/{id}/events),
// show the skill-code timeline, the outcome, and a forced-code re-run side by side.
import { getJSON, postJSON } from "./api.js";
import {
  agentPicker, arrowKeysStep, chip, clearProbe, linkedStep, loadHealth, openInViewer, outcomeClass, outcomeText, probeStep,
  selectStep, showError, stepChip, stepItem, watchActivity,
} from "./common.js";
import { el, safeUrl, stepLabel } from "./dom.js";
import { FilmPlayer, stepFrame } from "./frames.js";

const $ = (id) => document.getElementById(id);
const form = $("run-form");
const errorBox = $("error");
const runButton = $("run");
const rerunButton = $("rerun");

const MAX_INSTRUCTION_CHARS = 500;  // the agent's limit (model/agent.py); longer is refused, never cut

// A paste longer than the limit is kept whole and said so, not truncated silently.
function countInstruction() {
  const length = $("instruction").value.length;
  const counter = $("instruction-count");
  counter.textContent = length > MAX_INSTRUCTION_CHARS * 0.8 ? `${length} / ${MAX_INSTRUCTION_CHARS} characters` : "";
  counter.classList.toggle("failure", length > MAX_INSTRUCTION_CHARS);
}
$("instruction").addEventListener("input", countInstruction);

let baseRun = null;     // the last run started from the form: the reference for re-runs
let shownRun = null;    // the run whose steps are on the page

function optionalInt(input) {
  const text = input.value.trim();
  if (text === "") return null;
  const value = Number(text);
  return Number.isInteger(value) ? value : text;  // a non-integer goes to the server, which says what is wrong
}

function formRequest() {
  const force = $("force-code").value;
  const body = {
    instruction: $("instruction").value,
    task: $("task").value || "auto",
    variation: optionalInt($("variation")),
    seed: optionalInt($("seed")),
    force_code: force === "" ? null : Number(force),
  };
  const maxSteps = optionalInt($("max-steps"));
  if (maxSteps !== null) body.max_steps = maxSteps;
  if ($("agent").value) body.agent = $("agent").value;
  return body;
}

function open3d(episodeId, t) {
  remember({ id: episodeId }, t, true);
  selectStep($("steps"), t);
  return openInViewer($("viewer"), errorBox, episodeId, t).then(() => $("viewer-note").classList.add("hidden"));
}

function probe(episodeId, t) {
  return probeStep($("probe"), errorBox, episodeId, t);
}

function describe(run) {
  const a = run.answer;
  const parts = [`task ${a.task}`];
  const m = a.match;
  if (m) {
    const runnerUp = m.runner_up ? `; runner-up ${m.runner_up.task} ${m.runner_up.score.toFixed(2)}` : "";
    parts[0] += ` (matched on "${m.shared_words.join('", "')}", score ${m.score.toFixed(2)} of 1 by ${m.method}${runnerUp})`;
  }
  if (a.variation !== null && a.variation !== undefined) {
    parts.push(a.variation_instruction ? `variation ${a.variation}: "${a.variation_instruction}"` : `variation ${a.variation}`);
  }
  if (a.seed !== null && a.seed !== undefined) parts.push(`seed ${a.seed}`);
  if (a.agent) parts.push(`agent ${a.agent}`);
  parts.push(run.request.force_code === null || run.request.force_code === undefined
    ? "agent chooses the codes" : `skill code ${run.request.force_code} forced`);
  return parts.join(", ");
}

let film = null;  // the episode's frames as a film (frames.js), built once the page is up

// Show step t: its line in the list selected and its frame in the film (a chip's click, the arrow keys).
function showStep(t) {
  if (selectStep($("steps"), t) && film) film.showStep(t);
}
arrowKeysStep($("steps"), showStep);

// Show `run` in the main panel (timeline, steps, film, status, outcome).
function display(run) {
  shownRun = run;
  $("run-panel").classList.remove("hidden");
  $("episodes-link").classList.add("hidden");  // shown once the episode has ended
  $("run-title").textContent = `Episode #${run.id}`;
  $("run-info").replaceChildren(
    el("span", { text: `"${run.answer.instruction ?? run.request.instruction}"` }), " - ", describe(run));
  const m = run.answer.match;
  if (m && m.score_meaning) {
    $("run-info").append(el("div", { class: "muted", id: "match-meaning", text: `score: ${m.score_meaning}` }));
  }
  const warnings = run.answer.warnings || [];
  if (warnings.length) {
    $("run-info").append(el("ul", { class: "warnings", id: "run-warnings" },
      ...warnings.map((w) => el("li", { class: "warning", text: w }))));
  }
  $("status").textContent = run.status;
  const outcome = $("outcome");
  outcome.textContent = "";
  outcome.className = "outcome";
  $("final-frame").replaceChildren();
  $("timeline").replaceChildren(...[...run.steps.values()].map((s) =>
    stepChip(chip(s.skill_code, { forced: s.forced }), s.t, showStep)));
  $("steps").replaceChildren(...[...run.steps.values()].map((s) => stepItem(s, (t) => open3d(run.id, t), (t) => probe(run.id, t), run.id)));
  film.setFrames([...run.steps.values()].map(stepFrame));
  clearProbe($("probe"));
  if (run.episode) renderDone(run);
}

function addStep(run, step) {
  if (step === null || typeof step !== "object" || run.steps.has(step.t)) return;  // replays are skipped
  run.steps.set(step.t, step);
  for (const timeline of run.timelines) {
    timeline.append(chip(step.skill_code, { forced: step.forced, agent: timeline.dataset.agent || null }));
  }
  if (shownRun === run) {
    if (run.status === "running") $("status").textContent = runningText(run);
    $("timeline").append(stepChip(chip(step.skill_code, { forced: step.forced }), step.t, showStep));
    $("steps").append(stepItem(step, (t) => open3d(run.id, t), (t) => probe(run.id, t), run.id));
    film.add(stepFrame(step));
  }
}

// While an episode runs: how far it is, in the one step numbering (the last step taken, of at most N).
function runningText(run) {
  const taken = run.steps.size;
  const most = run.request.max_steps || 25;
  return taken ? `running: ${stepLabel(taken - 1)} done, of at most ${most}` : "running";
}

function renderDone(run) {
  const episode = run.episode;
  for (const label of run.outcomes) {
    label.textContent = outcomeText(episode);
    label.className = `outcome ${outcomeClass(episode)}`;
  }
  if (shownRun !== run) return;
  $("status").textContent = episode.status;
  const outcome = $("outcome");
  outcome.textContent = outcomeText(episode);
  outcome.className = `outcome ${outcomeClass(episode)}`;
  const entry = $("episodes-link");  // beside the outcome, not in it: the outcome says only how it ended
  entry.href = `/episodes?episode=${encodeURIComponent(episode.id)}`;
  entry.classList.remove("hidden");
  if (episode.final_frame_urls) {
    film.add({ t: (episode.steps || []).length, urls: episode.final_frame_urls, label: "after the last step", final: true },
      false);
  }
  const finalUrl = safeUrl(episode.final_frame_url);
  $("final-frame").replaceChildren(...(finalUrl ? [
    el("h3", { text: "Final frame" }),
    el("img", { src: finalUrl, alt: "front camera after the last step", width: 192, height: 192 }),
  ] : []));
}

function finish(run, episode) {
  if (run.episode) return;
  for (const step of episode.steps || []) addStep(run, step);
  run.episode = episode;
  run.status = episode.status;
  if (run.source) run.source.close();
  renderDone(run);
  if (run === baseRun) rerunButton.disabled = false;
}

function subscribe(run) {
  const source = new EventSource(`/episodes/${encodeURIComponent(run.id)}/events`);
  run.source = source;
  const parse = (event) => {
    try { return JSON.parse(event.data); } catch { return null; }
  };
  source.addEventListener("step", (event) => addStep(run, parse(event)));
  source.addEventListener("status", (event) => {
    const data = parse(event);
    if (!data || !data.status) return;
    run.status = data.status;
    if (shownRun === run) $("status").textContent = data.status === "running" ? runningText(run) : data.status;
  });
  source.addEventListener("done", (event) => {
    const episode = parse(event);
    if (episode) finish(run, episode);
  });
  source.addEventListener("error", async () => {
    if (run.episode) return;
    // The stream broke (or the server closed it early): ask for the episode itself.
    try {
      const episode = await getJSON(`/episodes/${encodeURIComponent(run.id)}`);
      if (episode.status === "finished" || episode.status === "failed") finish(run, episode);
      else if (source.readyState === EventSource.CLOSED) setTimeout(() => !run.episode && subscribe(run), 1000);
    } catch (err) {
      if (source.readyState === EventSource.CLOSED) showError(errorBox, err);
    }
  });
}

// A refusal's "did you mean": each phrasing a button that puts it in the box and runs it.
function offerSuggestions(suggestions) {
  if (!suggestions.length) return;
  errorBox.append(el("div", { class: "suggestions" }, "try: ", ...suggestions.map((text) => el("button", {
    type: "button", class: "suggestion", text,
    onclick: () => { $("instruction").value = text; $("task").value = "auto"; form.requestSubmit(); },
  }))));
}

async function start(request) {
  showError(errorBox, null);
  runButton.disabled = true;
  rerunButton.disabled = true;
  try {
    const answer = await postJSON("/episodes", request);
    const run = { id: answer.id, request, answer, status: answer.status || "queued", steps: new Map(),
      timelines: [], outcomes: [], episode: null, source: null };
    subscribe(run);
    return run;
  } catch (err) {
    showError(errorBox, err);
    offerSuggestions(err.suggestions || []);
    return null;
  } finally {
    runButton.disabled = false;
    if (baseRun && baseRun.episode) rerunButton.disabled = false;
  }
}

// Stop streaming a run that is no longer on the page.
function stop(run) {
  if (run && run.source && !run.episode) run.source.close();
}

function compareColumn(run, title, link = null) {
  const agent = link === null ? null : run.answer.agent;  // the first run's codes are plain, another agent's square
  const timeline = el("div", { class: "timeline", dataset: { agent: agent || "" } },
    ...[...run.steps.values()].map((s) => chip(s.skill_code, { forced: s.forced, agent })));
  const outcome = el("span", { class: `outcome ${run.episode ? outcomeClass(run.episode) : ""}`,
    text: run.episode ? outcomeText(run.episode) : "" });
  run.timelines.push(timeline);
  run.outcomes.push(outcome);
  const heading = link === null ? el("h3", { text: `#${run.id}: ${title}` })
    : el("h3", {}, el("a", { href: `/live?episode=${encodeURIComponent(link)}`, text: `#${run.id}` }), `: ${title}`);
  return el("div", { class: "column" }, heading, el("p", { class: "muted", text: describe(run) }), timeline, outcome);
}

// The page's URL names the episode shown (/live?episode=ID): a reload or a shared link shows it again.
let comparedIds = [];  // the other agents' episodes beside the shown one (&compare=B,C in the URL)

function remember(run, t = null, view3d = false) {
  const step = t === null ? "" : `&t=${encodeURIComponent(t)}${view3d ? "&view=3d" : ""}`;
  const compare = comparedIds.length ? `&compare=${comparedIds.map((id) => encodeURIComponent(id)).join(",")}` : "";
  history.replaceState(null, "", `/live?episode=${encodeURIComponent(run.id)}${compare}${step}`);
}

// A run object for an episode already logged, as `start` makes one for a new episode.
function loggedRun(episode) {
  const request = { instruction: episode.instruction, task: episode.task, variation: episode.variation,
    seed: episode.seed, force_code: episode.forced_code, max_steps: episode.max_steps };
  if (episode.agent) request.agent = episode.agent;
  const answer = { id: episode.id, task: episode.task, variation: episode.variation, seed: episode.seed,
    instruction: episode.instruction, variation_instruction: episode.variation_instruction, agent: episode.agent,
    match: (episode.notes && episode.notes.match) || null, warnings: (episode.notes && episode.notes.warnings) || [] };
  const run = { id: episode.id, request, answer, status: episode.status, steps: new Map(), timelines: [],
    outcomes: [], episode: null, source: null };
  for (const step of episode.steps || []) run.steps.set(step.t, step);
  return run;
}

// An episode already logged (a reload, a link): shown as it stands, streamed on if it still runs.
async function restore(episodeId, compareIds = []) {
  const episode = await getJSON(`/episodes/${encodeURIComponent(episodeId)}`);
  const run = loggedRun(episode);
  $("instruction").value = episode.instruction;
  if (episode.agent && [...$("agent").options].some((option) => option.value === episode.agent)) {
    $("agent").value = episode.agent;
    $("agent").dispatchEvent(new Event("change"));
  }
  baseRun = run;
  display(run);
  if (episode.status === "finished" || episode.status === "failed") finish(run, episode);
  else subscribe(run);
  if (compareIds.length) {  // a shared comparison: the other agents' episodes beside it, as they were run
    const others = [];
    for (const id of compareIds) {
      const other = await getJSON(`/episodes/${encodeURIComponent(id)}`);
      const otherRun = loggedRun(other);
      if (other.status === "finished" || other.status === "failed") otherRun.episode = other;
      others.push(otherRun);
    }
    comparedIds = others.map((other) => other.id);
    $("compare").replaceChildren(compareColumn(run, `agent ${run.answer.agent}`),
      ...others.map((other) => compareColumn(other, `agent ${other.answer.agent}`, other.id)));
    for (const other of others) if (!other.episode) subscribe(other);
    $("compare-section").classList.remove("hidden");
  }
}

form.addEventListener("submit", async (event) => {
  event.preventDefault();
  const request = formRequest();
  const run = await start(request);
  if (!run) return;
  for (const old of new Set([baseRun, shownRun])) stop(old);
  comparedIds = [];
  remember(run);
  baseRun = run;
  $("compare-section").classList.add("hidden");
  $("compare").replaceChildren();
  display(run);
  if ($("every-agent").checked) await onEveryOtherAgent(run);
});

// The same instruction, task, variation and seed on each other agent, in parallel (each agent has
// its own workers); their timelines and outcomes side by side under the first run's.
async function onEveryOtherAgent(first) {
  const a = first.answer;
  const others = [...$("agent").options].map((option) => option.value).filter((name) => name !== a.agent);
  const runs = [first];
  for (const name of others) {
    const run = await start({ ...first.request, task: a.task, variation: a.variation, seed: a.seed, agent: name });
    if (run) runs.push(run);
    if (baseRun !== first) {  // the reader ran something else meanwhile: this comparison is no longer shown
      runs.slice(1).forEach(stop);
      return;
    }
  }
  $("compare").replaceChildren(...runs.map((run) => compareColumn(run, `agent ${run.answer.agent}`,
    run === first ? null : run.id)));
  $("compare-section").classList.remove("hidden");
  comparedIds = runs.slice(1).map((run) => run.id);
  remember(first);  // the comparison in the page's link
}

rerunButton.addEventListener("click", async () => {
  if (!baseRun) return;
  const code = Number($("rerun-code").value);
  const a = baseRun.answer;
  const request = { ...baseRun.request, task: a.task ?? baseRun.request.task,
    variation: a.variation ?? baseRun.request.variation, seed: a.seed ?? baseRun.request.seed, force_code: code };
  const base = baseRun;
  const run = await start(request);
  if (!run) return;
  if (shownRun !== base) stop(shownRun);
  base.timelines = [];
  base.outcomes = [];
  $("compare").replaceChildren(
    compareColumn(base, base.request.force_code == null ? "agent's own codes" : `forced code ${base.request.force_code}`),
    compareColumn(run, `forced code ${code}`));
  $("compare-section").classList.remove("hidden");
  comparedIds = [];
  remember(run);
  display(run);
});

async function init() {
  film = new FilmPlayer($("film"));
  const health = await loadHealth();
  watchActivity();  // the queue badge follows the server
  const agents = await agentPicker($("agent"), $("agent-label"));
  $("every-agent-label").classList.toggle("hidden", agents.length < 2);
  // The code choices follow the chosen agent's codebook.
  const codes = () => {
    const agent = agents.find((a) => a.name === $("agent").value) || (health && health.model) || {};
    const size = Number(agent.codebook_size) || 0;
    const options = () => Array.from({ length: size }, (_, k) => el("option", { value: String(k), text: `code ${k}` }));
    $("force-code").replaceChildren(el("option", { value: "", text: "none (the agent chooses)" }), ...options());
    $("rerun-code").replaceChildren(...options());
    $("form-note").textContent = agent.use_skill === false ? "this model has no skill level: forcing a code has no effect" : "";
  };
  codes();
  $("agent").addEventListener("change", codes);
  try {
    const tasks = await getJSON("/tasks");
    const select = $("task");
    const examples = $("instruction-examples");
    for (const task of tasks) {
      select.append(el("option", { value: task.name, text: `${task.name} (${task.variations} variations)` }));
      for (const text of task.instructions || []) examples.append(el("option", { value: text }));
    }
  } catch (err) {
    showError(errorBox, err);
  }
  const linked = new URLSearchParams(location.search).get("episode");
  if (linked !== null) {
    try {
      const step = linkedStep();
      const compare = (new URLSearchParams(location.search).get("compare") || "").split(",").filter((id) => /^\d+$/.test(id));
      await restore(linked, compare);
      if (step && selectStep($("steps"), step.t)) {  // a link to one step (and its 3D view)
        film.showStep(step.t);
        remember({ id: Number(linked) }, step.t, step.view3d);
        if (step.view3d) await open3d(Number(linked), step.t);
      }
    } catch (err) {
      showError(errorBox, err);
    }
  }
}

init();
