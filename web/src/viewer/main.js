// The viewer page: choose a sample scene or upload meshes, pick the hand, submit a whole-body job, follow its
// progress, then look at the result (parts, close-up, reach animation, metrics, downloads). `?job=<id>` opens a job.
import { Api, meshFromFile } from "./api.js";
import { PARTS, SceneView, summary } from "./scene3d.js";

const $ = (id) => document.getElementById(id);
const KEY_STORE = "grasp-service-api-key";
const METRICS = [
  ["hand_object_contact_ratio", "hand–object contact ratio", ""],
  ["hand_object_penetration_pct", "hand–object penetration", "%"],
  ["body_receptacle_penetration_pct", "body–receptacle penetration", "%"],
  ["hand_match_error_mm", "hand match error", "mm"],
  ["lowest_vertex_z_m", "lowest vertex z", "m"],
  ["gaze_angle_deg", "gaze angle", "°"],
  ["touching", "hand touches the object", ""],
];

const api = new Api("", () => $("api-key").value);
const view = new SceneView($("view"));
const state = { job: null, sample: 0, status: "idle", model: null, follow: null };
window.graspViewer = { state, view, api, inspect };

function setStatus(status, text) {
  state.status = status;
  document.body.dataset.status = status;
  $("status").textContent = text || status;
  $("status").className = `status ${status}`;
}

function setProgress(p) {
  const fraction = Math.max(0, Math.min(1, p?.fraction ?? 0));
  $("progress-bar").style.width = `${(100 * fraction).toFixed(0)}%`;
  $("progress-text").textContent = p ? `${p.stage} ${p.iteration}/${p.total}` : "";
}

function showError(err) {
  setStatus("error", err.code ? `${err.code}: ${err.message}` : String(err.message || err));
}

async function loadSamples() {
  const { samples } = await api.get("/v1/samples");
  const select = $("sample");
  select.replaceChildren(...samples.map((s) => new Option(s.title, s.name)));
  select.title = samples[0]?.description || "";
  select.onchange = () => { select.title = samples.find((s) => s.name === select.value)?.description || ""; };
}

async function buildRequest() {
  const source = document.querySelector("input[name=source]:checked").value;
  let body;
  if (source === "sample") {
    body = await api.get(`/v1/samples/${encodeURIComponent($("sample").value)}`);
  } else {
    const [obj, rec] = [$("object-file").files[0], $("receptacle-file").files[0]];
    if (!obj || !rec) throw new Error("choose an object mesh and a receptacle mesh (z-up, metres)");
    body = { object: { mesh: await meshFromFile(obj) }, receptacle: { mesh: await meshFromFile(rec) } };
  }
  return {
    ...body, hand: $("hand").value, num_samples: Number($("num-samples").value) || 1,
    optimization: { profile: $("profile").value },
  };
}

async function submit() {
  try {
    $("submit").disabled = true;
    setStatus("submitting", "submitting…");
    const job = await api.post("/v1/wholebody", await buildRequest());
    history.replaceState(null, "", `?job=${encodeURIComponent(job.job_id)}`);
    await openJob(job.job_id);
  } catch (err) {
    showError(err);
  } finally {
    $("submit").disabled = false;
  }
}

async function cancel() {
  if (!state.job) return;
  try {
    await api.delete(`/v1/jobs/${state.job}`);
  } catch (err) {
    showError(err);
  }
}

async function openJob(jobId) {
  state.job = jobId;
  $("job-id").textContent = jobId;
  state.follow?.abort();
  state.follow = new AbortController();
  let job = await api.get(`/v1/jobs/${jobId}`);
  if (!["succeeded", "failed", "cancelled"].includes(job.status)) {
    setStatus(job.status);
    $("cancel").disabled = false;
    await api.follow(jobId, (name, data) => {
      setProgress(data.progress);
      if (name === "progress") setStatus(data.status);
    }, state.follow.signal);
    $("cancel").disabled = true;
    job = await api.get(`/v1/jobs/${jobId}`);
  }
  setProgress(job.progress);
  if (job.status !== "succeeded") {
    setStatus(job.status, job.error ? `${job.status}: ${job.error.code}: ${job.error.message}` : job.status);
    return;
  }
  setStatus("loading", "succeeded — loading the avatar…");
  const count = job.result.samples.length;
  $("sample-index").replaceChildren(...Array.from({ length: count }, (_, i) => new Option(`sample ${i}`, i)));
  state.result = job.result;
  state.hand = job.result.samples[0]?.mano?.side || "right";
  await showSample(0);
}

function downloadLink(label, path) {
  const a = document.createElement("a");
  a.textContent = label;
  a.href = api.url(path);
  a.onclick = async (ev) => {  // with an API key the file must be fetched with the header
    if (!$("api-key").value.trim()) return;
    ev.preventDefault();
    const blob = await api.blob(path);
    window.open(URL.createObjectURL(blob), "_blank");
  };
  return a;
}

async function showSample(i) {
  state.sample = i;
  const sample = state.result.samples[i];
  const base = `/v1/jobs/${state.job}`;
  const rows = METRICS.filter(([k]) => k in sample.metrics).map(([k, label, unit]) => {
    const v = sample.metrics[k];
    const text = typeof v === "boolean" ? (v ? "yes" : "no") : `${Number(v).toFixed(3)} ${unit}`;
    const tr = document.createElement("tr");
    tr.append(Object.assign(document.createElement("th"), { textContent: label }),
              Object.assign(document.createElement("td"), { textContent: text }));
    return tr;
  });
  $("metrics").replaceChildren(...rows);
  $("links").replaceChildren(
    downloadLink("result.json", base), downloadLink("avatar.glb", `${base}/avatar.glb?sample=${i}`),
    downloadLink("avatar.glb (4 influences)", `${base}/avatar.glb?sample=${i}&influences=4`),
    downloadLink("scene.glb", `${base}/scene.glb?sample=${i}`),
    downloadLink("preview.png", `${base}/preview.png?sample=${i}`));
  state.model = await view.load(api.url(`${base}/scene.glb?sample=${i}&rigged=true&influences=4`), api.headers(),
                                state.hand, sample.approach_direction);
  for (const name of PARTS) view.setVisible(name, $(`show-${name}`).checked);
  $("result").hidden = false;
  setStatus("succeeded", `succeeded — job ${state.job}, sample ${i}`);
}

// Load any glTF with the page's three.js and tell what it holds (used by the browser test).
async function inspect(url) {
  const gltf = await view.loader(api.headers()).loadAsync(url);
  return summary(gltf);
}

function init() {
  $("api-key").value = sessionStorage.getItem(KEY_STORE) || "";
  $("api-key").onchange = () => sessionStorage.setItem(KEY_STORE, $("api-key").value);
  $("submit").onclick = submit;
  $("cancel").onclick = cancel;
  $("play").onclick = () => view.play();
  $("close-up").onclick = () => { view.closeUp(); $("show-receptacle").checked = false; };
  $("overview").onclick = () => { $("show-receptacle").checked = true; view.setVisible("receptacle", true);
                                  view.overview(); };
  $("sample-index").onchange = (ev) => showSample(Number(ev.target.value)).catch(showError);
  for (const name of PARTS) $(`show-${name}`).onchange = (ev) => view.setVisible(name, ev.target.checked);
  for (const radio of document.querySelectorAll("input[name=source]")) {
    radio.onchange = () => { $("upload").hidden = radio.value !== "upload"; };
  }
  setStatus("idle", "ready");
  loadSamples().catch(showError);
  const job = new URLSearchParams(location.search).get("job");
  if (job) openJob(job).catch(showError);
}

init();
