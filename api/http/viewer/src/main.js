// The viewer page: pick a subject, an avatar, an outfit and an animation; play it as it streams in;
// follow the job of an animation still being computed; start a new animation of the built-in dance.
// window.fiteViewer exposes the state and timings (read by the browser test).

import "./viewer.css";
import { Api, isAbort } from "./api.js";
import { FrameStore } from "./frames.js";
import { PointScene } from "./scene.js";

const $ = (id) => document.getElementById(id);
const root = $("viewer");
const api = new Api();
const scene = new PointScene($("canvas"));
const TERMINAL = ["succeeded", "failed", "cancelled"];

const state = {
  animation: null,
  store: null,
  arrays: null,
  shown: -1,
  clock: 0,
  fps: 30,
  speed: 1,
  playing: false,
  job: null, // AbortController of the job being followed
  generation: 0, // bumped on every new selection, so that late answers of an old one are dropped
  wanted: null, // animation id to select once the list has it
  sizeSetByUser: false, // else the point size follows each animation's point count
};

const stats = {
  openedAt: null, // performance.now() when the download of the shown animation's frames began
  firstFrameMs: null, // from then to its first frame drawn
  firstFrameSincePageMs: null, // from navigation start
  bytes: 0,
  renders: 0, // canvas draws while playing
  framesShown: 0, // distinct frames put on screen while playing
  playingMs: 0,
  jobEvents: [],
};
window.fiteViewer = { state, stats };

function short(id) {
  return id ? id.slice(0, 12) : ""; // the kind prefix and 8 hex digits
}

function setStatus(text) {
  $("status").textContent = text || "";
}

function report(err) {
  if (!isAbort(err)) setStatus(err?.message || String(err));
}

/** Runs an async handler; its errors go to the status line (never unhandled). */
function run(fn) {
  return (...args) => Promise.resolve(fn(...args)).catch(report);
}

function fill(select, items, label, value) {
  const keep = value ?? select.value;
  select.replaceChildren();
  for (const item of items) {
    const [v, text] = label(item);
    select.add(new Option(text, v));
  }
  if (!items.length) select.add(new Option("(none)", ""));
  select.disabled = !items.length;
  if (items.some((item) => label(item)[0] === keep)) select.value = keep;
}

// ---- lists ------------------------------------------------------------------------------------

async function loadSubjects() {
  setStatus("");
  const subjects = await api.list("/v1/subjects");
  fill($("subject"), subjects, (s) => [s.id, `${s.name} (${short(s.id)})`]);
  await loadAvatars();
}

async function loadAvatars() {
  const subject = $("subject").value;
  const avatars = subject ? await api.list(`/v1/avatars?subject_id=${encodeURIComponent(subject)}`) : [];
  state.avatars = avatars;
  fill($("avatar"), avatars, (a) => [a.id, `${a.name} (${short(a.id)})${a.artefact_id ? "" : " - not trained"}`]);
  await loadOutfits();
}

function currentAvatar() {
  return (state.avatars || []).find((a) => a.id === $("avatar").value) || null;
}

async function loadOutfits() {
  const avatar = currentAvatar();
  const outfits = avatar ? avatar.outfits : [];
  fill($("outfit"), outfits, (o) => [o, o]);
  $("animate-dance").disabled = !(avatar?.artefact_id && outfits.length);
  await loadAnimations();
}

async function loadAnimations() {
  const avatar = currentAvatar();
  const outfit = $("outfit").value;
  let animations = [];
  if (avatar && outfit) {
    animations = (await api.list(`/v1/avatars/${encodeURIComponent(avatar.id)}/animations`)).filter(
      (a) => a.outfit === outfit,
    );
  }
  state.animations = animations;
  const label = (a) => [a.id, `${a.motion} (${short(a.id)}): ${a.frames ? `${a.frames} frames` : "computing"}`];
  fill($("animation"), animations, label, state.wanted);
  state.wanted = null;
  await openAnimation(animations.find((a) => a.id === $("animation").value) || null);
}

// ---- jobs -------------------------------------------------------------------------------------

function showJob(job, event) {
  const box = $("job");
  box.hidden = false;
  box.dataset.state = job.state;
  box.dataset.events = String(Number(box.dataset.events) + 1);
  stats.jobEvents.push({ event, state: job.state, fraction: job.progress?.fraction ?? null });
  $("job-title").textContent = `${job.kind} job ${short(job.id)}: ${job.state}`;
  const p = job.progress || {};
  const bar = $("job-progress");
  if (job.state === "succeeded") bar.value = 1;
  else if (p.fraction != null) bar.value = p.fraction;
  else bar.removeAttribute("value");
  const parts = [];
  if (p.stage) parts.push(p.stage);
  if (p.step != null && p.total != null) parts.push(`${p.step} / ${p.total}`);
  if (p.eta_s != null && !TERMINAL.includes(job.state)) parts.push(`about ${Math.ceil(p.eta_s)} s left`);
  if (job.error) parts.push(`${job.error.what}: ${job.error.why}`);
  $("job-text").textContent = parts.join(" - ");
}

/** Follows the animation's job until it ends; plays the animation if it succeeded. */
async function waitForAnimation(animation, generation) {
  const controller = new AbortController();
  state.job = controller;
  $("job").dataset.events = "0";
  root.dataset.state = "computing";
  $("loaded-label").textContent = "frames not computed yet: following the job";
  const job = await api.followJob(animation.job_id, (j, event) => showJob(j, event), controller.signal);
  if (generation !== state.generation) return;
  if (job.state !== "succeeded") {
    root.dataset.state = "job-" + job.state;
    setStatus(`the animation's job ${job.state}${job.error ? `: ${job.error.why}` : ""}`);
    return;
  }
  const done = await api.json(`/v1/animations/${encodeURIComponent(animation.id)}`);
  if (generation !== state.generation) return;
  const option = [...$("animation").options].find((o) => o.value === done.id);
  if (option) option.text = `${done.motion} (${short(done.id)}): ${done.frames} frames`;
  await play(done, generation);
}

async function animateDance() {
  const avatar = currentAvatar();
  const outfit = $("outfit").value;
  if (!avatar || !outfit) return;
  $("animate-dance").disabled = true; // until the job exists (no double click)
  let job;
  try {
    job = await api.post(`/v1/avatars/${encodeURIComponent(avatar.id)}/animations`, { outfit, motion: "dance" });
  } finally {
    $("animate-dance").disabled = !currentAvatar()?.artefact_id;
  }
  showJob(job, "created");
  state.wanted = job.target_id;
  await loadAnimations();
}

// ---- playback ---------------------------------------------------------------------------------

function stop() {
  state.generation += 1;
  state.store?.abort();
  state.job?.abort();
  state.store = null;
  state.job = null;
  state.animation = null;
  setPlaying(false);
  state.shown = -1;
  root.dataset.frame = "-1";
  root.dataset.loaded = "0";
  root.dataset.frames = "0";
  root.dataset.animation = "";
  $("frame").disabled = true;
  $("play").disabled = true;
  $("frame-label").textContent = "- / -";
}

async function openAnimation(animation) {
  stop();
  const generation = state.generation;
  $("job").hidden = true;
  if (!animation) {
    root.dataset.state = "empty";
    $("loaded-label").textContent = "no animation";
    return;
  }
  root.dataset.animation = animation.id;
  if (animation.frames) await play(animation, generation);
  else if (animation.job_id) await waitForAnimation(animation, generation);
  else setStatus(`animation ${animation.id} has no frames and no job`);
}

async function play(animation, generation) {
  stats.openedAt = performance.now();
  stats.firstFrameMs = null;
  root.dataset.firstFrame = "";
  const store = new FrameStore(api, animation);
  state.store = store;
  state.animation = animation;
  state.arrays = scene.setCloud(animation.points);
  state.fps = animation.fps || 30;
  state.clock = 0;
  state.shown = -1;
  root.dataset.frames = String(animation.frames);
  root.dataset.state = "loading";
  const slider = $("frame");
  slider.max = String(animation.frames - 1);
  slider.value = "0";
  slider.disabled = false;
  $("play").disabled = false;
  await store.load((s) => {
    if (generation !== state.generation) return;
    root.dataset.loaded = String(s.loaded);
    stats.bytes = s.bytes;
    $("loaded-label").textContent =
      `${s.loaded} / ${s.total} frames loaded (${(s.bytes / 1048576).toFixed(1)} MiB), ${s.points} points`;
    if (state.shown < 0) {
      // the first frame: fit the camera to it, point size from the points' density, and play
      scene.userMoved = false;
      scene.frame(...s.bounds());
      if (!state.sizeSetByUser) setSize(defaultSizeMm(s.points));
      show(0);
      setPlaying(true);
    } else if (s.loaded === s.total && !scene.userMoved) {
      scene.frame(...s.bounds()); // every frame in view (the motion may travel)
    }
  });
  if (generation === state.generation) root.dataset.state = "ready";
}

function show(frame) {
  const store = state.store;
  if (!store || !store.has(frame) || frame === state.shown) return;
  store.read(frame, state.arrays.positions, state.arrays.normals);
  scene.cloudChanged();
  state.shown = frame;
  if (state.playing) stats.framesShown += 1;
  $("frame").value = String(frame);
  $("frame-label").textContent = `${frame + 1} / ${store.total}`;
  root.dataset.frame = String(frame);
}

function setPlaying(on) {
  state.playing = on && !!state.store;
  $("play").textContent = state.playing ? "Pause" : "Play";
  root.dataset.playing = String(state.playing);
}

let last = null;
function tick(now) {
  const dt = last == null ? 0 : Math.min((now - last) / 1000, 0.25);
  last = now;
  const store = state.store;
  if (state.playing && store && store.loaded > 0) {
    stats.playingMs += dt * 1000;
    state.clock += dt * state.fps * state.speed;
    if (state.clock >= store.total && store.loaded === store.total) state.clock %= store.total;
    if (state.clock >= store.loaded) state.clock = store.loaded - 1; // wait for the next chunk
    show(Math.floor(state.clock));
  }
  if (scene.render()) {
    if (state.playing) stats.renders += 1;
    if (stats.firstFrameMs == null && state.shown >= 0) {
      stats.firstFrameMs = now - stats.openedAt;
      stats.firstFrameSincePageMs = now;
      root.dataset.firstFrame = "drawn";
    }
  }
  requestAnimationFrame(tick);
}

// ---- controls ---------------------------------------------------------------------------------

const BODY_AREA_M2 = 1.8; // about a clothed adult's surface
/** Splats a little wider than the mean spacing of N points over a body's surface. */
function defaultSizeMm(points) {
  const spacingMm = 1000 * Math.sqrt(BODY_AREA_M2 / points);
  return Math.max(2, Math.min(Number($("size").max), Math.round(1.2 * spacingMm)));
}

function setSize(mm) {
  $("size").value = String(mm);
  sizeChanged();
}

function sizeChanged() {
  const mm = Number($("size").value);
  $("size-label").textContent = `${mm} mm`;
  scene.setPointSize(mm / 1000);
}

$("api-key").value = api.key;
$("api-key").addEventListener(
  "change",
  run(() => {
    api.setKey($("api-key").value);
    return loadSubjects();
  }),
);
$("key-form").addEventListener("submit", (e) => {
  e.preventDefault();
  $("api-key").blur(); // Enter: the change event applies the key
});
$("subject").addEventListener("change", run(loadAvatars));
$("avatar").addEventListener("change", run(loadOutfits));
$("outfit").addEventListener("change", run(loadAnimations));
$("animation").addEventListener(
  "change",
  run(() => openAnimation(state.animations.find((a) => a.id === $("animation").value) || null)),
);
$("animate-dance").addEventListener("click", run(animateDance));
$("play").addEventListener("click", () => setPlaying(!state.playing));
$("frame").addEventListener("input", () => {
  setPlaying(false);
  const k = Math.min(Number($("frame").value), (state.store?.loaded ?? 1) - 1);
  state.clock = k;
  show(k);
});
$("speed").addEventListener("change", () => (state.speed = Number($("speed").value)));
$("size").addEventListener("input", () => {
  state.sizeSetByUser = true;
  sizeChanged();
});
$("fit").addEventListener("click", () => {
  if (state.store?.loaded) scene.frame(...state.store.bounds());
});
$("by-normal").addEventListener("change", () => scene.setColourByNormal($("by-normal").checked));
window.addEventListener("keydown", (e) => {
  if (e.code === "Space" && e.target === document.body) {
    e.preventDefault();
    setPlaying(!state.playing);
  }
});

sizeChanged();
requestAnimationFrame(tick);
if (root.dataset.auth === "keys" && !api.key) {
  root.dataset.state = "needs-key";
  setStatus("This server needs an API key: enter one above (`fite keys create --tenant T` makes one).");
  $("api-key").focus();
} else {
  run(loadSubjects)();
}
