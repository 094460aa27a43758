// Skills page: a gallery of skill codes (GET /skills) and the word/task x code heatmaps.
import { getJSON } from "./api.js";
import { chip, loadHealth, showError, watchActivity } from "./common.js";
import { el } from "./dom.js";

const MAX_TASKS = 3;
const MAX_EXAMPLES = 3;
const MAX_WORDS = 8;

// How the clouds size their words: by how specific a word is to the code (log-odds z against all
// other codes; Monroe et al. 2008), or by raw count (where "the button" tops every code).
function weighting() {
  return document.getElementById("weighting").value;
}

// Whose uses of a code count: the episodes' (the default), /predict's, or both (GET /skills?source=).
function source() {
  return document.getElementById("source").value;
}

function cloud(code) {
  const src = (kind) => `/skills/${encodeURIComponent(code)}/wordcloud.png?source=${source()}&weighting=${kind}`;
  const image = el("img", { class: "wordcloud", src: src(weighting()), alt: `word cloud of skill code ${code}`,
    width: 400, height: 200 });
  image.addEventListener("error", () => {
    if (image.src.endsWith("weighting=specific")) image.src = src("count");  // one code: nothing to contrast
    else image.replaceWith(el("div", { class: "empty", text: "no word cloud yet" }));
  });
  return image;
}

function card(entry) {
  const code = Number(entry.code);
  const tasks = Object.entries(entry.tasks || {}).sort((a, b) => b[1] - a[1]).slice(0, MAX_TASKS);
  const words = (entry.top_words || []).slice(0, MAX_WORDS);
  const specific = (entry.specific_words || []).slice(0, MAX_WORDS);
  const examples = (entry.examples || []).slice(0, MAX_EXAMPLES);
  const count = Number(entry.count) || 0;
  const image = cloud(code);

  return el("article", { class: "card", dataset: { code: String(code) } },
    el("div", { class: "card-head" }, chip(code),
      el("h3", {}, el("a", { href: `/?code=${code}`, text: `code ${code}`, title: "a link to this code's card" })),
      el("span", { class: "count", text: `${count} use${count === 1 ? "" : "s"}` })),
    image,
    specific.length ? el("div", {},
      el("div", { class: "label", text: "most specific words (log-odds z)" }),
      el("div", { class: "muted", text: specific.map(([word, z]) => `${word} (${Number(z).toFixed(1)})`).join(", ") })) : null,
    words.length ? el("div", {},
      el("div", { class: "label", text: "most used words" }),
      el("div", { class: "muted", text: words.map(([word, n]) => `${word} (${n})`).join(", ") })) : null,
    el("div", {},
      el("div", { class: "label", text: "top tasks" }),
      tasks.length ? el("ul", {}, ...tasks.map(([task, n]) => el("li", { text: `${task}: ${n}` })))
        : el("div", { class: "muted", text: "none" })),
    el("div", {},
      el("div", { class: "label", text: "example instructions" }),
      examples.length ? el("ul", {}, ...examples.map((text) => el("li", { text: `"${text}"` })))
        : el("div", { class: "muted", text: "none" })),
  );
}

function loadMatrix(id, url) {
  const image = document.getElementById(id);
  const figure = image.closest("figure");
  image.classList.remove("hidden");  // a reload after another source: try again
  figure.querySelector(".empty")?.remove();
  image.addEventListener("error", () => {
    image.classList.add("hidden");
    if (!figure.querySelector(".empty")) figure.prepend(el("div", { class: "empty", text: "no heatmap yet" }));
  }, { once: true });
  image.src = `${url}${url.includes("?") ? "&" : "?"}n=${Date.now()}`;  // the matrices change as codes are logged
}

async function loadAnalysis() {
  let report;
  try {
    report = await getJSON("/skills/analysis");
  } catch (err) {
    return;  // no analysis ships with this agent: the section stays hidden
  }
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
  document.getElementById("analysis-phase").src = "/skills/analysis/phase.png";
  document.getElementById("analysis-task").src = "/skills/analysis/task.png";
  document.getElementById("analysis-section").classList.remove("hidden");
}

// The codes' cards, summary and matrices from GET /skills (of the uses the source filter picks).
async function loadCodes() {
  const errorBox = document.getElementById("error");
  const gallery = document.getElementById("gallery");
  const empty = document.getElementById("empty");
  const summary = document.getElementById("summary");
  const matrices = document.getElementById("matrices-section");
  try {
    const skills = await getJSON(`/skills?source=${encodeURIComponent(source())}`);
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
    const query = `?source=${encodeURIComponent(source())}`;
    loadMatrix("matrix-words", `/skills/matrix/words.png${query}`);
    loadMatrix("matrix-tasks", `/skills/matrix/tasks.png${query}`);
  } catch (err) {
    showError(errorBox, err);
    matrices.classList.add("hidden");
  }
}

const REFRESH_MS = 3000;  // while episodes run, the cards are redrawn at most this often

async function main() {
  loadHealth();
  loadAnalysis();
  const gallery = document.getElementById("gallery");
  document.getElementById("weighting").addEventListener("change", () => {
    for (const image of gallery.querySelectorAll("article.card")) {
      image.querySelector(".wordcloud, .empty").replaceWith(cloud(Number(image.dataset.code)));
    }
  });
  document.getElementById("source").addEventListener("change", () => loadCodes());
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
