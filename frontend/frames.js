// The episode's camera frames: every step's four cameras, larger on click, and a player that
// plays the episode as a film with a step counter. Frames come from
// /episodes/{id}/frames/{t}/{camera}.png (the observation the agent acted on at step t).
import { el, safeUrl, stepLabel } from "./dom.js";

export const CAMERAS = ["front", "left_shoulder", "right_shoulder", "wrist"];
const FILM_MS = 600;  // a frame every 0.6 s: slow enough to follow the arm, the way a step is watched

// The four cameras of one observation, large, in a modal dialog (Escape or the button closes it).
export function showCameras(urls, title) {
  const dialog = el("dialog", { class: "cameras-dialog", "aria-label": title },
    el("div", { class: "cameras-head" },
      el("strong", { text: title }),
      el("button", { type: "button", class: "small secondary", text: "close", onclick: () => dialog.close() })),
    el("div", { class: "cameras-grid" }, ...CAMERAS.map((camera) => {
      const url = safeUrl(urls?.[camera]);
      return el("figure", {},
        url ? el("img", { src: url, alt: `${camera} camera, ${title}`, width: 256, height: 256 }) : el("div", { class: "frame" }),
        el("figcaption", { text: camera.replace("_", " ") }));
    })));
  dialog.addEventListener("close", () => dialog.remove());
  dialog.addEventListener("click", (event) => { if (event.target === dialog) dialog.close(); });  // the backdrop
  document.body.append(dialog);
  dialog.showModal();
  return dialog;
}

// A step's thumbnail (the front camera) that opens all four cameras when clicked.
export function frameButton(urls, frontUrl, title) {
  const url = safeUrl(frontUrl || urls?.front);
  if (!url) return el("div", { class: "frame" });
  return el("button", { type: "button", class: "frame-button", title: `${title}: click for all four cameras`,
    onclick: () => showCameras(urls || { front: url }, title) },
    el("img", { class: "frame", src: url, alt: `front camera, ${title}`, width: 96, height: 96 }));
}

// The film: one camera at a time, a slider over the frames, play/pause, "step n of N".
export class FilmPlayer {
  constructor(container) {
    this.frames = [];  // {t, urls, label}
    this.index = 0;
    this.timer = null;
    this.image = el("img", { class: "film-image", alt: "", width: 256, height: 256 });
    this.camera = el("select", { class: "film-camera", "aria-label": "camera" },
      ...CAMERAS.map((c) => el("option", { value: c, text: c.replace("_", " ") })));
    this.play = el("button", { type: "button", class: "small film-play", text: "play" });
    this.slider = el("input", { type: "range", class: "film-slider", min: "0", max: "0", value: "0", "aria-label": "frame" });
    this.counter = el("span", { class: "film-counter muted", "aria-live": "polite" });
    this.root = el("div", { class: "film hidden" },
      this.image, el("div", { class: "film-controls" }, this.play, this.slider, this.counter, this.camera));
    this.camera.addEventListener("change", () => this.show(this.index));
    this.slider.addEventListener("input", () => { this.stop(); this.show(Number(this.slider.value)); });
    this.play.addEventListener("click", () => (this.timer ? this.stop() : this.start()));
    container.replaceChildren(this.root);
  }

  // Every frame of an episode at once (a finished one), or frame by frame as its steps stream in.
  setFrames(frames) {
    this.stop();
    this.frames = [];
    for (const frame of frames) this.add(frame, false);
    this.show(Math.min(this.index, Math.max(0, this.frames.length - 1)));
  }

  add(frame, follow = true) {
    if (!frame || !safeUrl(frame.urls?.front)) return;
    const at = this.frames.findIndex((f) => f.t === frame.t);
    if (at >= 0) this.frames[at] = frame; else this.frames.push(frame);
    this.frames.sort((a, b) => a.t - b.t);
    this.root.classList.toggle("hidden", !this.frames.length);
    this.slider.max = String(Math.max(0, this.frames.length - 1));
    if (follow && !this.timer) this.show(this.frames.length - 1); else this.show(this.index);
  }

  show(index) {
    if (!this.frames.length) return;
    this.index = Math.max(0, Math.min(index, this.frames.length - 1));
    const frame = this.frames[this.index];
    const camera = this.camera.value;
    const url = safeUrl(frame.urls[camera]) || safeUrl(frame.urls.front);
    if (this.image.getAttribute("src") !== url) this.image.src = url;
    this.image.alt = `${camera} camera, ${frame.label}`;
    this.slider.value = String(this.index);
    const steps = this.frames.filter((f) => !f.final).length;
    this.counter.textContent = frame.final ? `after the last step (${steps} steps)` : stepLabel(frame.t, steps);
  }

  // The frame of step t (the observation the agent acted on there).
  showStep(t) {
    const index = this.frames.findIndex((f) => f.t === t && !f.final);
    if (index >= 0) { this.stop(); this.show(index); }
  }

  start() {
    if (this.frames.length < 2) return;
    if (this.index >= this.frames.length - 1) this.show(0);
    this.play.textContent = "pause";
    this.timer = setInterval(() => {
      this.show(this.index + 1);
      if (this.index >= this.frames.length - 1) this.stop();  // the last frame stays up
    }, FILM_MS);
  }

  stop() {
    if (this.timer) clearInterval(this.timer);
    this.timer = null;
    this.play.textContent = "play";
  }
}

// The film's frames of an episode view: one per step, and the observation after the last step.
export function episodeFrames(episode) {
  const frames = (episode.steps || []).map(stepFrame);
  if (episode.final_frame_urls) {
    frames.push({ t: (episode.steps || []).length, urls: episode.final_frame_urls, label: "after the last step", final: true });
  }
  return frames;
}

export function stepFrame(step) {
  return { t: step.t, urls: step.frame_urls || { front: step.frame_url }, label: `before step ${step.t}` };
}
