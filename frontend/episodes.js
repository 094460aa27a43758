// Episodes page: GET /episodes with filters and pagination; a row opens GET /episodes/{id}.
import { getJSON, query } from "./api.js";
import {
  arrowKeysStep, chip, clearProbe, formatDate, formatSeconds, latestOnly, linkedStep, loadAgents, loadHealth, openInViewer,
  outcomeClass, outcomeText, probeStep, selectStep, showError, stepChip, stepItem, watchActivity,
} from "./common.js";
import { el, safeUrl } from "./dom.js";
import { FilmPlayer, episodeFrames, frameButton } from "./frames.js";

const $ = (id) => document.getElementById(id);
const errorBox = $("error");
const FILTERS = ["task", "source", "status", "success", "agent", "limit"];
let severalAgents = false;  // the rows name their agent only when the server has more than one
let offset = 0;
let total = 0;
let selectedId = null;
let selectedT = null;  // the step shown, kept in the URL (&t=)

function filters() {
  const values = {};
  for (const name of FILTERS) values[name] = $(`filter-${name}`).value;
  return values;
}

function syncUrl() {
  const url = `${window.location.pathname}${query({ ...filters(), offset: offset || "", episode: selectedId ?? "",
    t: selectedId !== null && selectedT !== null ? selectedT : "" })}`;
  window.history.replaceState(null, "", url);
}

function restoreFromUrl() {
  const params = new URLSearchParams(window.location.search);
  for (const name of FILTERS) {
    const value = params.get(name);
    const select = $(`filter-${name}`);
    if (value === null) continue;
    if (![...select.options].some((option) => option.value === value)) {
      select.append(el("option", { value, text: value }));
    }
    select.value = value;
  }
  const start = Number(params.get("offset"));
  offset = Number.isInteger(start) && start > 0 ? start : 0;
}

function row(episode) {
  const outcome = outcomeText(episode);
  const tr = el("tr", { tabindex: "0", dataset: { id: String(episode.id) } },
    el("td", { class: "num", text: episode.id }),
    el("td", { text: episode.task ?? "" }),
    el("td", { class: "instruction", text: episode.instruction ?? "" }),
    el("td", { text: severalAgents && episode.agent ? `${episode.source ?? ""} (agent ${episode.agent})`
      : episode.source ?? "" }),
    el("td", { text: episode.status ?? "" }),
    el("td", {}, outcome ? el("span", { class: `badge ${outcomeClass(episode)}`, text: outcome }) : ""),
    el("td", { class: "num", text: episode.steps ?? "" }),
    el("td", { class: "num", text: formatSeconds(episode.seconds) }),
    el("td", { text: formatDate(episode.created_at) }),
  );
  if (episode.id === selectedId) tr.classList.add("selected");
  const open = () => showEpisode(episode.id);
  tr.addEventListener("click", open);
  tr.addEventListener("keydown", (event) => {
    if (event.key === "Enter" || event.key === " ") { event.preventDefault(); open(); }
  });
  return tr;
}

const listTurn = latestOnly();  // filters changed quickly: only the newest list draws

async function loadList() {
  const isCurrent = listTurn();
  showError(errorBox, null);
  syncUrl();
  const f = filters();
  try {
    const page = await getJSON(`/episodes${query({ ...f, offset })}`);
    if (!isCurrent()) return;
    const items = page.items || [];
    total = Number(page.total) || 0;
    if (!items.length && offset > 0 && total > 0) {  // past the end (e.g. after a filter change)
      offset = Math.max(0, Math.floor((total - 1) / Number(f.limit)) * Number(f.limit));
      return loadList();
    }
    document.querySelector("#episodes tbody").replaceChildren(...items.map(row));
    $("empty").classList.toggle("hidden", items.length > 0);
    $("page-info").textContent = items.length
      ? `${offset + 1}-${offset + items.length} of ${total}` : `0 of ${total}`;
    $("prev").disabled = offset <= 0;
    $("next").disabled = offset + items.length >= total;
  } catch (err) {
    if (!isCurrent()) return;
    showError(errorBox, err);
  }
}

let detailFilm = null;  // the shown episode's film

// Show step t of the shown episode: its line selected, its frame in the film (a chip, the arrow keys).
function showDetailStep(t) {
  if (selectStep($("detail-steps"), t) && detailFilm) detailFilm.showStep(t);
  selectedT = t;
  syncUrl();
}
arrowKeysStep($("detail-steps"), showDetailStep);

async function showEpisode(id, t = null) {
  selectedId = id;
  selectedT = t;
  syncUrl();
  for (const tr of document.querySelectorAll("#episodes tbody tr")) {
    tr.classList.toggle("selected", tr.dataset.id === String(id));
  }
  showError(errorBox, null);
  try {
    const episode = await getJSON(`/episodes/${encodeURIComponent(id)}`);
    if (selectedId !== id) return;
    const steps = episode.steps || [];
    $("detail").classList.remove("hidden");
    const path = `/episodes/${encodeURIComponent(episode.id)}`;
    $("detail-title").replaceChildren(`Episode #${episode.id} `,
      el("a", { href: `/live?episode=${encodeURIComponent(episode.id)}`, text: "open on the Live page" }), " · export ",
      el("a", { href: `${path}/export`, download: "", id: "export-json", text: "JSON",
        title: "every step (code, action, trace) and every frame, in one file" }), " ",
      el("a", { href: `${path}/export?format=hdf5`, download: "", id: "export-h5", text: "HDF5",
        title: "images per camera, actions, codes and traces as arrays (docs/api.md)" }));
    const variation = episode.variation_instruction
      ? `variation ${episode.variation}: "${episode.variation_instruction}"` : `variation ${episode.variation}`;
    const parts = [`task ${episode.task}`, variation, `seed ${episode.seed}`,
      `source ${episode.source}`, episode.agent ? `agent ${episode.agent}` : "", outcomeText(episode)];
    if (episode.forced_code !== null && episode.forced_code !== undefined) parts.push(`forced code ${episode.forced_code}`);
    $("detail-info").replaceChildren(el("span", { text: `"${episode.instruction}"` }), " - ", parts.filter(Boolean).join(", "));
    const notes = episode.notes || {};
    if (notes.match) {
      $("detail-info").append(el("div", { class: "muted", text: `matched by ${notes.match.method}, score ` +
        `${notes.match.score.toFixed(2)} of 1: ${notes.match.score_meaning || ""}` }));
    }
    if ((notes.warnings || []).length) {
      $("detail-info").append(el("ul", { class: "warnings" }, ...notes.warnings.map((w) => el("li", { class: "warning", text: w }))));
    }
    $("detail-timeline").replaceChildren(...steps.map((s) =>
      stepChip(chip(s.skill_code, { forced: Boolean(s.forced) }), s.t, showDetailStep)));
    const items = steps.map((s) => stepItem(s, (t) => openInViewer($("viewer"), errorBox, episode.id, t)
      .then(() => $("viewer-note").classList.add("hidden")), (t) => probeStep($("probe"), errorBox, episode.id, t), episode.id));
    clearProbe($("probe"));
    if (safeUrl(episode.final_frame_url)) {
      items.push(el("li", { class: "step" },
        frameButton(episode.final_frame_urls, episode.final_frame_url, "after the last step"),
        el("div", { class: "meta" }, el("span", { class: "t", text: "final observation" }))));
    }
    const film = new FilmPlayer($("detail-film"));
    detailFilm = film;
    film.setFrames(episodeFrames(episode));
    $("detail-steps").replaceChildren(...items);
    if (!steps.length) $("detail-steps").append(el("li", { class: "muted", text: "no steps recorded" }));
    if (t !== null && selectStep($("detail-steps"), t)) film.showStep(t);  // a link to one step
    else $("detail").scrollIntoView({ behavior: "smooth", block: "start" });
  } catch (err) {
    if (selectedId !== id) return;
    showError(errorBox, err);
  }
}

async function init() {
  // a link to an episode (and a step), read before the list rewrites the URL with the filters
  const linked = new URLSearchParams(window.location.search).get("episode");
  const linkedT = linkedStep()?.t ?? null;
  loadHealth();
  const agents = await loadAgents();
  severalAgents = agents.length > 1;
  $("filter-agent").append(...agents.map((agent) => el("option", { value: agent.name, text: agent.name })));
  $("filter-agent-label").classList.toggle("hidden", !severalAgents);
  restoreFromUrl();
  $("filters").addEventListener("submit", (event) => { event.preventDefault(); offset = 0; loadList(); });
  for (const name of FILTERS) $(`filter-${name}`).addEventListener("change", () => { offset = 0; loadList(); });
  $("refresh").addEventListener("click", () => loadList());
  $("prev").addEventListener("click", () => { offset = Math.max(0, offset - Number(filters().limit)); loadList(); });
  $("next").addEventListener("click", () => { offset += Number(filters().limit); loadList(); });
  const list = loadList();
  // episodes queued, started, finished or stepped elsewhere: the list follows without a reload
  watchActivity((now, before) => {
    if (["episodes", "running", "queued", "steps"].some((key) => now[key] !== before[key])) loadList();
  });
  try {
    const tasks = await getJSON("/tasks");
    const select = $("filter-task");
    const chosen = select.value;
    for (const task of tasks) {
      if (![...select.options].some((option) => option.value === task.name)) {
        select.append(el("option", { value: task.name, text: task.name }));
      }
    }
    select.value = chosen;
  } catch (err) {
    showError(errorBox, err);
  }
  await list;
  if (linked !== null && /^\d+$/.test(linked)) await showEpisode(Number(linked), linkedT);
}

init();
