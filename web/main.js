// duet's web page: loads the model and text encoder, samples two-person motion on the
// visitor's GPU (WebGPU, inside the wasm module) and plays it as stick figures on a 2D canvas.
import init, { Duet, skeletonParents } from './pkg/duet_web.js';

const $ = (sel) => document.querySelector(sel);
const COLOURS = [[28, 90, 190], [214, 78, 22]]; // person 1 blue, person 2 orange
const BACKGROUND = 'rgb(250,250,246)';
const FPS = 20;
const JOINTS = 22;
const HEAD = 15;
const NO_WEBGPU = 'This browser has no WebGPU. Use a recent Chrome or Edge, '
  + 'or Firefox/Safari with WebGPU enabled.';
const ASSETS = ['model.safetensors', 'minilm/tokenizer.json', 'minilm/config.json',
  'minilm/model.safetensors'];

let duet = null;     // the opened engine
let result = null;   // the latest sample
let clip = null;     // {poses, joints, view}: what the canvas plays
let pending = null;  // promise of the sample started by the last click
let drawn = 0;       // frames drawn so far (the test hook waits on it)

function setStatus(text, error = false) {
  const el = $('#status');
  el.textContent = text;
  el.classList.toggle('error', error);
}

const message = (e) => (e && e.message) || String(e);

// ---- loading ---------------------------------------------------------------------------

const mb = (n) => (n / 1e6).toFixed(1);

// Fetches every asset at once, reporting the bytes received over the bytes announced.
async function fetchAll(urls) {
  const got = urls.map(() => 0);
  const totals = urls.map(() => 0);
  const report = () => {
    const sum = (a) => a.reduce((x, y) => x + y, 0);
    const total = totals.every((t) => t > 0) ? ` / ${mb(sum(totals))}` : '';
    setStatus(`downloading the model and text encoder: ${mb(sum(got))}${total} MB`);
  };
  return Promise.all(urls.map(async (url, i) => {
    const res = await fetch(url);
    if (!res.ok) throw new Error(`could not fetch ${url}: HTTP ${res.status}`);
    totals[i] = Number(res.headers.get('content-length')) || 0;
    const reader = res.body.getReader();
    const chunks = [];
    for (;;) {
      const { done, value } = await reader.read();
      if (done) break;
      chunks.push(value);
      got[i] += value.length;
      report();
    }
    const bytes = new Uint8Array(got[i]);
    let at = 0;
    for (const c of chunks) { bytes.set(c, at); at += c.length; }
    return bytes;
  }));
}

async function load() {
  const adapter = navigator.gpu && (await navigator.gpu.requestAdapter());
  if (!adapter) throw new Error('no WebGPU');
  // The browser names its adapter here; the engine's own description cannot.
  const named = adapter.info ? [adapter.info.vendor, adapter.info.architecture, adapter.info.description].filter(Boolean).join(' ') : '';
  setStatus('loading the engine…');
  await init();
  parents = Array.from(skeletonParents());
  const [model, tokenizer, config, encoder] = await fetchAll(ASSETS);
  setStatus('opening the GPU and uploading the weights…');
  const text = new TextDecoder();
  duet = await Duet.open(model, text.decode(tokenizer), text.decode(config), encoder);
  $('#frames').max = duet.maxFrames();
  $('#sample').disabled = false;
  const where = `WebGPU: ${named || duet.describe()}`;
  setStatus(`ready on ${where}`);
  return where;
}

const ready = load().catch((e) => {
  const msg = message(e).startsWith('no WebGPU') ? NO_WEBGPU : message(e);
  setStatus(msg, true);
  throw msg;
});
ready.catch(() => {}); // shown in #status; only the test hook needs the rejection

// ---- the form --------------------------------------------------------------------------

function updateMode() {
  const roles = $('#mode-roles').checked;
  $('#roles-fields').hidden = !roles;
  $('#symmetric-fields').hidden = roles;
}

function updateSampler() {
  $('#steps').disabled = $('#sampler').value === 'ddpm';
}

for (const id of ['#mode-roles', '#mode-symmetric']) $(id).addEventListener('change', updateMode);
$('#sampler').addEventListener('change', updateSampler);

// Clamps a number input to its bounds, writing the value used back into the field.
function intField(sel, lo, hi) {
  const el = $(sel);
  const v = Math.min(hi, Math.max(lo, Math.round(Number(el.value)) || 0));
  el.value = v;
  return v;
}

async function sample() {
  const symmetric = $('#mode-symmetric').checked;
  const text1 = symmetric ? $('#text').value : $('#actor').value;
  const text2 = symmetric ? $('#text').value : $('#receiver').value;
  const sampler = $('#sampler').value;
  const steps = intField('#steps', 1, 1000);
  const frames = intField('#frames', 1, duet.maxFrames());
  const seed = intField('#seed', 0, 4294967295) >>> 0;

  $('#sample').disabled = true;
  setStatus('sampling…');
  const poll = setInterval(() => {
    const [done, total] = duet.progress();
    if (total > 0) setStatus(`step ${done} / ${total}`);
  }, 100);
  try {
    const r = await duet.sample(text1, text2, sampler, steps, frames, seed);
    result = r;
    play(r.poses, r.joints());
    $('#caption1').textContent = `person 1 (blue): ${text1}`;
    $('#caption2').textContent = `person 2 (orange): ${text2}`;
    for (const id of ['#download-bvh1', '#download-bvh2', '#download-npy']) $(id).disabled = false;
    setStatus(`sampled in ${r.seconds.toFixed(2)} s`);
    return r;
  } catch (e) {
    setStatus(`sampling failed: ${message(e)}`, true);
    throw e;
  } finally {
    clearInterval(poll);
    $('#sample').disabled = false;
  }
}

$('#form').addEventListener('submit', (e) => {
  e.preventDefault();
  if (!duet) return;
  pending = sample();
  pending.catch(() => {}); // shown in #status
});

// ---- downloads -------------------------------------------------------------------------

function download(name, data, type) {
  const url = URL.createObjectURL(new Blob([data], { type }));
  const a = document.createElement('a');
  a.href = url;
  a.download = name;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 1000);
}

$('#download-bvh1').addEventListener('click', () => download('person1.bvh', result.bvh(0), 'text/plain'));
$('#download-bvh2').addEventListener('click', () => download('person2.bvh', result.bvh(1), 'text/plain'));
$('#download-npy').addEventListener('click', () => download('joints.npy', result.npy(), 'application/octet-stream'));

// ---- the view --------------------------------------------------------------------------

const canvas = $('#view');
const ctx = canvas.getContext('2d', { willReadFrequently: true });
let parents = []; // from the module, once init() has loaded it
const joint = (c, p, t, j) => {
  const i = ((p * c.poses + t) * JOINTS + j) * 3;
  return [c.joints[i], c.joints[i + 1], c.joints[i + 2]];
};

// A fixed 3/4 perspective camera for the whole clip: 20 degrees above, turned 35 degrees off
// the side view of the line between the two persons (person 1 on the left), aimed at the
// clip's bounding box; the projected clip is then scaled to fill the canvas.
function makeView(c) {
  const axis = [0, 2].map((k) => {
    let s = 0;
    for (let t = 0; t < c.poses; t++) s += joint(c, 1, t, 0)[k] - joint(c, 0, t, 0)[k];
    return s;
  });
  const yaw = Math.hypot(...axis) > 1e-6 ? Math.atan2(axis[0], axis[1]) - Math.PI / 2 + 0.6 : 0.6;
  const lo = [Infinity, Infinity, Infinity];
  const hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < c.joints.length; i += 3) {
    for (let k = 0; k < 3; k++) {
      lo[k] = Math.min(lo[k], c.joints[i + k]);
      hi[k] = Math.max(hi[k], c.joints[i + k]);
    }
  }
  const centre = lo.map((l, k) => (l + hi[k]) / 2);
  const size = Math.max(1, Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]));
  const pitch = 0.35;
  const d = [Math.cos(pitch) * Math.sin(yaw), Math.sin(pitch), Math.cos(pitch) * Math.cos(yaw)];
  const eye = centre.map((m, k) => m + 2.5 * size * d[k]);
  const f = d.map((x) => -x);                                  // forward
  const rl = Math.hypot(f[0], f[2]);
  const r = [-f[2] / rl, 0, f[0] / rl];                        // right = forward × up
  const u = [r[1] * f[2] - r[2] * f[1], r[2] * f[0] - r[0] * f[2], r[0] * f[1] - r[1] * f[0]];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  // Camera-space projection: [x / depth, -y / depth, depth].
  const raw = (p) => {
    const v = [p[0] - eye[0], p[1] - eye[1], p[2] - eye[2]];
    const z = dot(v, f);
    return [dot(v, r) / z, -dot(v, u) / z, z];
  };
  let [x0, y0, x1, y1] = [Infinity, Infinity, -Infinity, -Infinity];
  for (let i = 0; i < c.joints.length; i += 3) {
    const [x, y] = raw([c.joints[i], c.joints[i + 1], c.joints[i + 2]]);
    [x0, y0, x1, y1] = [Math.min(x0, x), Math.min(y0, y), Math.max(x1, x), Math.max(y1, y)];
  }
  const margin = 30;
  const scale = Math.min((canvas.width - 2 * margin) / Math.max(x1 - x0, 1e-6),
    (canvas.height - 2 * margin) / Math.max(y1 - y0, 1e-6));
  const ox = canvas.width / 2 - scale * (x0 + x1) / 2;
  const oy = canvas.height / 2 - scale * (y0 + y1) / 2;
  const pad = 0.5;
  const ground = [[lo[0] - pad, lo[2] - pad], [hi[0] + pad, lo[2] - pad],
    [hi[0] + pad, hi[2] + pad], [lo[0] - pad, hi[2] + pad]].map(([x, z]) => [x, lo[1], z]);
  return {
    scale,
    ground,
    // Canvas pixels and depth of a world point.
    project(p) {
      const [x, y, z] = raw(p);
      return [ox + scale * x, oy + scale * y, z];
    },
  };
}

function play(poses, joints) {
  clip = { poses, joints, start: null }; // the clip starts at its first drawn frame
  clip.view = makeView(clip);
}

function drawPerson(c, p, t) {
  const pts = [];
  for (let j = 0; j < JOINTS; j++) pts.push(c.view.project(joint(c, p, t, j)));
  const colour = `rgb(${COLOURS[p].join(',')})`;
  ctx.strokeStyle = colour;
  ctx.fillStyle = colour;
  ctx.lineWidth = 3;
  ctx.lineCap = 'round';
  ctx.beginPath();
  for (let j = 1; j < JOINTS; j++) {
    ctx.moveTo(pts[j][0], pts[j][1]);
    ctx.lineTo(pts[parents[j]][0], pts[parents[j]][1]);
  }
  ctx.stroke();
  ctx.beginPath();
  ctx.arc(pts[HEAD][0], pts[HEAD][1], c.view.scale * 0.09 / pts[HEAD][2], 0, 2 * Math.PI);
  ctx.fill();
}

function draw(now) {
  ctx.fillStyle = BACKGROUND;
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  if (clip) {
    clip.start ??= now;
    const t = Math.floor((now - clip.start) * FPS / 1000) % clip.poses;
    const g = clip.view.ground.map((p) => clip.view.project(p));
    ctx.beginPath();
    g.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
    ctx.closePath();
    ctx.fillStyle = 'rgb(232,232,224)';
    ctx.fill();
    ctx.strokeStyle = 'rgb(160,160,150)';
    ctx.lineWidth = 1.5;
    ctx.stroke();
    // The person farther from the camera first, so the nearer one is drawn over it.
    const depth = (p) => clip.view.project(joint(clip, p, t, 0))[2];
    const order = depth(0) > depth(1) ? [0, 1] : [1, 0];
    for (const p of order) drawPerson(clip, p, t);
  }
  drawn++;
  requestAnimationFrame(draw);
}
requestAnimationFrame(draw);

// ---- test hook -------------------------------------------------------------------------
// window.duetPage, for the headless-browser tests (tests/web):
//   ready            resolves to the adapter name once loaded; rejects with the status message
//   run(options)     fills the form ({text} → symmetric, else {actor, receiver}; sampler, steps,
//                    frames, seed optional), clicks #sample, waits for the sample and one drawn
//                    frame: {poses, joints, seconds, status}; rejects if sampling failed
//   tokenize(text)   the token ids as an array
//   colourCounts()   canvas pixels near each person's colour (every channel within 40)
function fill(sel, value) {
  if (value !== undefined) $(sel).value = value;
}

const nextFrame = () => new Promise((res) => requestAnimationFrame(res));

window.duetPage = {
  ready,
  async run({ actor, receiver, text, sampler, steps, frames, seed } = {}) {
    await ready;
    $(text === undefined ? '#mode-roles' : '#mode-symmetric').checked = true;
    updateMode();
    fill('#actor', actor);
    fill('#receiver', receiver);
    fill('#text', text);
    fill('#sampler', sampler);
    updateSampler();
    fill('#steps', steps);
    fill('#frames', frames);
    fill('#seed', seed);
    if ($('#sample').disabled) throw new Error('a sample is already running');
    pending = null;
    $('#sample').click();
    if (!pending) throw new Error('#sample did not start a sample');
    const r = await pending;
    const seen = drawn;
    while (drawn <= seen) await nextFrame();
    return { poses: r.poses, joints: Array.from(r.joints()), seconds: r.seconds,
      status: $('#status').textContent };
  },
  tokenize: (text) => Array.from(duet.tokenize(text)),
  colourCounts() {
    const { data } = ctx.getImageData(0, 0, canvas.width, canvas.height);
    const counts = [0, 0];
    for (let i = 0; i < data.length; i += 4) {
      COLOURS.forEach((c, p) => {
        if (Math.abs(data[i] - c[0]) <= 40 && Math.abs(data[i + 1] - c[1]) <= 40
          && Math.abs(data[i + 2] - c[2]) <= 40) counts[p]++;
      });
    }
    return { person1: counts[0], person2: counts[1] };
  },
};
