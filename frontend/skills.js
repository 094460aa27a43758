// Skills page: a gallery of skill codes (GET /skills) and the word/task x code heatmaps.
import { getJSON } from "./api.js";
import { agentPicker, agentQuery, chip, latestOnly, loadHealth, showError, watchActivity } from "./common.js";
import { el } from "./dom.js";

const MAX_TASKS = 3;
const MAX_EXAMPLES = 3;
const MAX_WORDS = 8;

// How the clouds size their words: by how specific a word is to the code (log-odds z against all
// other codes; Monroe et al. 2008), or by raw count (where "the button" tops every code).
function weighting() {
  return document.getElementById("weighting").value;
}

// Whose uses of a code count: the episodes' (the default), /predict's, or both (GET /skills?source=),
// and, when the server has several agents, of which one (each model has its own codes).
function source() {
  return document.getElementById("source").value;
}

function query() {
  return `?source=${encodeURIComponent(source())}${agentQuery(document.getElementById("agent"))}`;
}

function cloud(code) {
  const q = query();  // the card's own source and agent, even when its fallback loads after a change
  const src = (kind) => `/skills/${encodeURIComponent(code)}/wordcloud.png${q}&weighting=${kind}`;
  const image = el("img", { class: "wordcloud", src: src(weighting()), alt: `word cloud of skill code ${code}`,
    width: 400, height: 200 });
  image.addEventListener("error", () => {
    if (image.src.endsWith("weighting=specific")) image.src = src("count");  // one code: nothing to contrast
    else image.replaceWith(el("div", { class: "empty", text: "no word cloud yet" }));
  });
  return image;
}

// What the code's episode steps were (GET /skills `usage`): how many, the phases they matched, a
// histogram of the step index where it is used, and what its actions do.
function usageView(usage) {
  if (!usage) return null;
  const phases = Object.entries(usage.phases).slice(0, 3)
    .map(([phase, n]) => `${phase} ${Math.round((100 * n) / usage.steps)}%`).join(", ");
  const indices = Object.entries(usage.step_index).map(([t, n]) => [Number(t), n]);
  const last = Math.max(...indices.map(([t]) => t));
  const most = Math.max(...indices.map(([, n]) => n));
  const counts = new Map(indices);
  const bars = [];
  for (let t = 0; t <= last; t += 1) {
    const n = counts.get(t) || 0;
    bars.push(el("span", { class: "step-bar", style: `height: ${Math.max(1, Math.round((24 * n) / most))}px`,
      title: `step ${t}: ${n} use${n === 1 ? "" : "s"}` }));
  }
  return el("div", { class: "usage" },
    el("div", { class: "label", text: `${usage.steps} step${usage.steps === 1 ? "" : "s"} in ${usage.episodes} `
      + `episode${usage.episodes === 1 ? "" : "s"}` }),
    // live episodes carry no expert phase: the line only where some step has one
    Object.keys(usage.phases).some((phase) => phase !== "unlabelled")
      ? el("div", { class: "muted phases", text: `phases: ${phases}` }) : null,
    el("div", { class: "step-hist", title: "where in the episode it is used: a bar per step index, from step 0" }, ...bars),
    el("div", { class: "muted", text: `its actions close the gripper ${Math.round(100 * usage.closes_gripper)}% of the time, `
      + `${(100 * usage.mean_height_above_table_m).toFixed(0)} cm above the table on average` }),
    ...(usage.ends_nearest_known ? [el("div", { class: "muted ends-nearest",
      title: `of the ${usage.ends_nearest_known} steps that recorded it`,
      text: `they end nearest ${Object.entries(usage.ends_nearest)
        .map(([part, n]) => `${part} ${Math.round((100 * n) / usage.ends_nearest_known)}%`).join(", ")}` })] : []));
}

function card(entry) {
  const code = Number(entry.code);
  const tasks = Object.entries(entry.tasks || {}).sort((a, b) => b[1] - a[1]).slice(0, MAX_TASKS);
  const words = (entry.top_words || []).slice(0, MAX_WORDS);
  const specific = (entry.specific_words || []).slice(0, MAX_WORDS);
  const byTask = entry.examples_by_task || {};
  const count = Number(entry.count) || 0;
  const image = cloud(code);

  return el("article", { class: "card", dataset: { code: String(code) } },
    el("div", { class: "card-head" }, chip(code),
      el("h3", {}, el("a", { href: `/?code=${code}`, text: `code ${code}`, title: "a link to this code's card" })),
      el("span", { class: "count", text: `${count} use${count === 1 ? "" : "s"}` })),
    image,
    specific.length ? el("div", {},
      el("div", { class: "label", text: "most specific words (log-odds z)",
        title: "z: how much more often the word comes with this code than with the others, in standard errors " +
          "(weighted log-odds, Monroe et al. 2008); 2 or more is clearly this code's" }),
      el("div", { class: "muted", text: specific.map(([word, z]) => `${word} (${Number(z).toFixed(1)})`).join(", ") })) : null,
    words.length ? el("div", {},
      el("div", { class: "label", text: "most used words" }),
      el("div", { class: "muted", text: words.map(([word, n]) => `${word} (${n})`).join(", ") })) : null,
    usageView(entry.usage),
    el("div", {},
      el("div", { class: "label", text: "top tasks, with example instructions from each" }),
      tasks.length ? el("ul", { class: "task-examples" }, ...tasks.map(([task, n]) => el("li", {},
        el("span", { text: `${task}: ${n}` }),
        ...(byTask[task] || []).slice(0, MAX_EXAMPLES).map((text) => el("div", { class: "muted example", text: `"${text}"` })))))
        : el("div", { class: "muted", text: "none" })),
  );
}

// A heatmap as a table: a row per word (or task), a column per code, each cell's colour its share
// of the row's uses (scaled to the largest share shown, with a colour bar), its count on hover.
function heatTable(table, what) {
  const shares = table.counts.map((row) => {
    const total = row.reduce((sum, n) => sum + n, 0) || 1;
    return row.map((n) => n / total);
  });
  const top = Math.max(1e-9, ...shares.flat());
  const head = el("tr", {}, el("th", { text: what }), ...table.codes.map((code) => el("th", {}, chip(code))));
  const rows = table.rows.map((name, i) => el("tr", {}, el("th", { scope: "row", text: name }),
    ...table.counts[i].map((count, j) => {
      const share = shares[i][j];
      return el("td", { class: "heat-cell", style: `--share: ${(share / top).toFixed(3)}`,
        title: `${name} with code ${table.codes[j]}: ${count} (${(share * 100).toFixed(0)}% of the ${what}'s uses)`,
        dataset: { count: String(count) } });
    })));
  const bar = el("div", { class: "heat-bar" }, el("span", { text: "0%" }), el("span", { class: "heat-gradient" }),
    el("span", { class: "heat-top", text: `${(top * 100).toFixed(0)}% of a row's uses` }));
  return [el("div", { class: "table-scroll" }, el("table", { class: "heat-table" }, el("thead", {}, head),
    el("tbody", {}, ...rows))), bar];
}

async function loadMatrices(isCurrent) {
  const q = query();
  document.getElementById("matrix-words-png").href = `/skills/matrix/words.png${q}`;
  document.getElementById("matrix-tasks-png").href = `/skills/matrix/tasks.png${q}`;
  const picture = document.getElementById("codebook");
  document.getElementById("codebook-section").classList.remove("hidden");
  picture.src = `/skills/codebook.png${q}&n=${Date.now()}`;
  picture.onerror = () => document.getElementById("codebook-section").classList.add("hidden");  // no skill level
  const matrix = await getJSON(`/skills/matrix${q}`);
  if (!isCurrent()) return;
  for (const [id, table, what] of [["heat-words", matrix.words, "word"], ["heat-tasks", matrix.tasks, "task"]]) {
    const box = document.getElementById(id);
    box.replaceChildren(...(table.rows.length ? heatTable(table, what) : [el("div", { class: "empty", text: "no heatmap yet" })]));
  }
}

const analysisTurn = latestOnly();  // agents switched quickly: only the newest agent's analysis draws

async function loadAnalysis() {
  const isCurrent = analysisTurn();
  let report;
  try {
    report = await getJSON(`/skills/analysis${query()}`);
  } catch (err) {
    if (isCurrent()) document.getElementById("analysis-section").classList.add("hidden");
    return;  // no analysis ships with this agent: the section stays hidden
  }
  if (!isCurrent()) return;
  const fixed = (v) => (typeof v === "number" ? v.toFixed(3) : "-");
  document.getElementById("analysis-summary").textContent =
    `${report.codes_in_use} of ${report.codebook_size} codes in use over ${report.transitions} demo transitions, ` +
    `perplexity ${fixed(report.perplexity)}`;
  const rows = Object.entries(report.alignment || {}).map(([label, row]) => el("tr", {},
    el("td", { text: label }), el("td", { text: String(row.classes) }), el("td", { text: fixed(row.nmi) }),
    el("td", { text: fixed(row.nmi_chance) }), el("td", { text: fixed(row.purity) }),
    el("td", { text: fixed(row.purity_chance) })));
  document.querySelector("#analysis-table tbody").replaceChildren(...rows);
  const extra = report.baselines;
  if (extra) document.getElementById("analysis-baselines").textContent = (
    `beyond the step index, the code tells ${fixed(extra.phase_given_step_cmi)} nats about the phase ` +
    `(codes shuffled within each step: ${fixed(extra.phase_given_step_cmi_chance)}); the words tell ` +
    `${fixed(extra.word_information)} nats about the code (instructions shuffled within each task: ` +
    `${fixed(extra.word_information_task_shuffled)})`);
  document.getElementById("analysis-verdict").textContent = report.verdict ? `Verdict: ${report.verdict}.` : "";
  document.getElementById("analysis-phase").src = `/skills/analysis/phase.png${query()}`;
  document.getElementById("analysis-task").src = `/skills/analysis/task.png${query()}`;
  document.getElementById("analysis-section").classList.remove("hidden");
}

// The codes' cards, summary and matrices from GET /skills (of the uses the source filter picks).
const codesTurn = latestOnly();  // the filter changed quickly: only the newest gallery draws

async function loadCodes() {
  const isCurrent = codesTurn();
  const errorBox = document.getElementById("error");
  const gallery = document.getElementById("gallery");
  const empty = document.getElementById("empty");
  const summary = document.getElementById("summary");
  const matrices = document.getElementById("matrices-section");
  try {
    const skills = await getJSON(`/skills${query()}`);
    if (!isCurrent()) return;
    const codes = skills.codes || [];
    if (!codes.length) {
      empty.classList.remove("hidden");
      matrices.classList.add("hidden");
      gallery.replaceChildren();
      summary.textContent = `codebook of ${skills.codebook_size} codes; none used yet` +
        (source() === "episodes" ? "" : ` by ${document.getElementById("source").selectedOptions[0].text}`);
      return;
    }
    empty.classList.add("hidden");
    matrices.classList.remove("hidden");
    const total = codes.reduce((sum, entry) => sum + (Number(entry.count) || 0), 0);
    summary.textContent = `${codes.length} of ${skills.codebook_size} codes used, ${total} logged use${total === 1 ? "" : "s"}` +
      (skills.trained === false ? " (untrained agent: the codes carry no learned meaning yet)" : "");
    gallery.replaceChildren(...codes.map(card));
    await loadMatrices(isCurrent);
  } catch (err) {
    if (!isCurrent()) return;
    showError(errorBox, err);
    matrices.classList.add("hidden");
  }
}

const REFRESH_MS = 3000;  // while episodes run, the cards are redrawn at most this often

// The page's choices (agent, "count the uses of", word size) live in its URL: a link restores them.
const CHOICES = ["source", "weighting"];

function keepChoice(name, value) {
  const url = new URL(location.href);
  url.searchParams.set(name, value);
  history.replaceState(null, "", url);
}

function restoreChoices(params) {
  for (const name of CHOICES) {
    const select = document.getElementById(name);
    const value = params.get(name);
    if (value !== null && [...select.options].some((option) => option.value === value)) select.value = value;
  }
}

async function main() {
  loadHealth();
  const params = new URLSearchParams(location.search);
  restoreChoices(params);
  await agentPicker(document.getElementById("agent"), document.getElementById("agent-label"), params.get("agent"));
  loadAnalysis();
  const gallery = document.getElementById("gallery");
  document.getElementById("weighting").addEventListener("change", () => {
    keepChoice("weighting", weighting());
    for (const image of gallery.querySelectorAll("article.card")) {
      image.querySelector(".wordcloud, .empty").replaceWith(cloud(Number(image.dataset.code)));
    }
  });
  document.getElementById("source").addEventListener("change", () => { keepChoice("source", source()); loadCodes(); });
  document.getElementById("agent").addEventListener("change", () => {
    const url = new URL(location.href);  // the agent shown is part of the page's link
    url.searchParams.set("agent", document.getElementById("agent").value);
    history.replaceState(null, "", url);
    loadAnalysis();
    loadCodes();
  });
  await loadCodes();
  const linked = new URLSearchParams(location.search).get("code");  // /?code=K: that code's card
  const chosen = linked !== null && gallery.querySelector(`article.card[data-code="${CSS.escape(linked)}"]`);
  if (chosen) {
    chosen.classList.add("selected");
    chosen.scrollIntoView({ block: "center" });
  }
  let pending = null;
  watchActivity((now, before) => {  // new steps were logged: the clouds and counts change
    if (now.steps === before.steps || pending) return;
    pending = setTimeout(() => { pending = null; loadCodes(); }, REFRESH_MS);
  });
}

main();
