// The viewer's controller: uploads two meshes (or takes mesh ids), fetches their geometry,
// runs POST /v1/match, colours the source by position and the target through the map (the
// convention of `pdcmatch match --export-colors`), and shows the match's numbers.
// URL parameters: `source`, `target` (mesh ids), `autorun=1` and `confidence=1`.

import { Renderer } from './render.js';

const $ = (id) => document.getElementById(id);
const SIDES = ['source', 'target'];
const RECENT_KEY = 'pdcmatch-viewer-recent';

let renderer = null;
let current = null; // { geometry: [src, tgt], result, colors: {...} }

function setStatus(state, text) {
  document.body.dataset.state = state;
  const s = $('status');
  s.textContent = text;
  s.className = state === 'error' ? 'error' : '';
}

/// fetch() that retries a 503 (overloaded) after its Retry-After, and turns a problem+json
/// answer into an Error that says what the server said.
async function api(path, init = {}) {
  for (let attempt = 0; ; attempt++) {
    let res;
    try {
      res = await fetch(path, init);
    } catch (e) {
      throw new Error(`${path}: the server did not answer (${e.message}); is pdcmatch serve running?`);
    }
    if (res.status === 503 && attempt < 5) {
      const wait = Number(res.headers.get('retry-after')) || 1;
      setStatus('busy', `server busy, retrying in ${wait} s`);
      await new Promise((r) => setTimeout(r, wait * 1000));
      continue;
    }
    const text = await res.text();
    let body = null;
    try {
      body = text ? JSON.parse(text) : null;
    } catch (_) {
      body = null;
    }
    if (!res.ok) {
      const why = body && body.detail ? `${body.detail} (${body.code}, ${res.status})` : `HTTP ${res.status}`;
      throw new Error(`${path}: ${why}`);
    }
    return body;
  }
}

async function upload(file) {
  const form = new FormData();
  form.append('mesh', file, file.name);
  const view = await api('/v1/meshes', { method: 'POST', body: form });
  remember(view.mesh_id, file.name);
  return view.mesh_id;
}

async function geometry(id) {
  const g = await api(`/v1/meshes/${encodeURIComponent(id)}/geometry`);
  const positions = new Float32Array(g.vertices.length * 3);
  g.vertices.forEach((p, i) => positions.set(p, i * 3));
  const faces = new Uint32Array(g.faces.length * 3);
  g.faces.forEach((f, i) => faces.set(f, i * 3));
  return { positions, faces, n: g.vertices.length, nFaces: g.faces.length };
}

/// Each vertex's position, normalized per axis to [0, 1], as RGB.
function positionColors(positions) {
  const lo = [Infinity, Infinity, Infinity];
  const hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < positions.length; i++) {
    lo[i % 3] = Math.min(lo[i % 3], positions[i]);
    hi[i % 3] = Math.max(hi[i % 3], positions[i]);
  }
  const out = new Float32Array(positions.length);
  for (let i = 0; i < positions.length; i++) {
    out[i] = (positions[i] - lo[i % 3]) / Math.max(hi[i % 3] - lo[i % 3], 1e-12);
  }
  return out;
}

/// Vertex neighbours of a triangle list, as CSR arrays.
function adjacency(n, faces) {
  const deg = new Uint32Array(n + 1);
  for (let f = 0; f < faces.length; f += 3) {
    for (let k = 0; k < 3; k++) deg[faces[f + k] + 1] += 2;
  }
  for (let i = 0; i < n; i++) deg[i + 1] += deg[i];
  const next = deg.slice(0, n);
  const nbr = new Uint32Array(deg[n]);
  for (let f = 0; f < faces.length; f += 3) {
    for (let k = 0; k < 3; k++) {
      const [a, b, c] = [faces[f + k], faces[f + ((k + 1) % 3)], faces[f + ((k + 2) % 3)]];
      nbr[next[a]++] = b;
      nbr[next[a]++] = c;
    }
  }
  return { start: deg, nbr };
}

/// Pulls per-source-vertex values (`dim` each) onto the target: each target vertex gets the
/// mean of the source vertices matched to it. Uncovered vertices get the mean of covered
/// neighbours, ring by ring (the CLI transports them through the functional map instead), and
/// `fallback` where no covered vertex is connected to them.
function pullThroughMap(values, dim, map, target, fallback) {
  const n = target.n;
  const out = new Float32Array(n * dim);
  const count = new Uint32Array(n);
  map.forEach((j, i) => {
    for (let a = 0; a < dim; a++) out[j * dim + a] += values[i * dim + a];
    count[j] += 1;
  });
  const known = new Uint8Array(n);
  let covered = 0;
  for (let j = 0; j < n; j++) {
    if (count[j] === 0) continue;
    for (let a = 0; a < dim; a++) out[j * dim + a] /= count[j];
    known[j] = 1;
    covered += 1;
  }
  const { start, nbr } = adjacency(n, target.faces);
  for (let changed = true; changed;) {
    changed = false;
    const ring = [];
    for (let j = 0; j < n; j++) {
      if (known[j]) continue;
      const sum = new Float32Array(dim);
      let k = 0;
      for (let e = start[j]; e < start[j + 1]; e++) {
        const v = nbr[e];
        if (!known[v]) continue;
        for (let a = 0; a < dim; a++) sum[a] += out[v * dim + a];
        k += 1;
      }
      if (k > 0) ring.push([j, sum.map((s) => s / k)]);
    }
    for (const [j, c] of ring) {
      out.set(c, j * dim);
      known[j] = 1;
      changed = true;
    }
  }
  for (let j = 0; j < n; j++) {
    if (!known[j]) out.set(fallback, j * dim);
  }
  return { values: out, covered };
}

/// Low (blue) to high (red) through yellow.
const HEAT = [[0.19, 0.21, 0.58], [0.27, 0.46, 0.71], [0.67, 0.85, 0.91], [1.0, 1.0, 0.75],
  [0.99, 0.68, 0.38], [0.84, 0.19, 0.15]];

function heat(values) {
  const out = new Float32Array(values.length * 3);
  values.forEach((v, i) => {
    const t = Math.max(0, Math.min(1, Number.isFinite(v) ? v : 0)) * (HEAT.length - 1);
    const k = Math.min(HEAT.length - 2, Math.floor(t));
    const f = t - k;
    for (let a = 0; a < 3; a++) out[i * 3 + a] = HEAT[k][a] * (1 - f) + HEAT[k + 1][a] * f;
  });
  return out;
}

function applyColors() {
  if (!current || !renderer) return;
  const conf = $('confidence').checked;
  renderer.setColors(0, conf ? current.colors.sourceHeat : current.colors.source);
  renderer.setColors(1, conf ? current.colors.targetHeat : current.colors.target);
  $('legend').hidden = !conf;
}

function row(table, label, value, id) {
  const tr = table.insertRow();
  tr.insertCell().textContent = label;
  const td = tr.insertCell();
  td.textContent = value;
  if (id) td.id = id;
}

const fmt = (x, d = 3) => (typeof x === 'number' ? x.toFixed(d) : String(x));

function showStats(res, geo, covered, roundTrip) {
  const t = $('stats');
  t.replaceChildren();
  const q = res.quality;
  row(t, 'quality', q ? fmt(q.score) : 'n/a', 'quality');
  if (q) {
    row(t, '  mean confidence', fmt(q.mean_confidence));
    row(t, '  coverage', fmt(q.coverage));
    row(t, '  orthogonality residual', fmt(q.orthogonality_residual));
  }
  row(t, 'method', res.model ? `${res.method} (${res.model})` : res.method);
  row(t, 'k', res.k);
  row(t, 'source', `${res.n_source} vertices, ${geo[0].nFaces} faces`, 'n-source');
  row(t, 'target', `${res.n_target} vertices, ${geo[1].nFaces} faces`, 'n-target');
  row(t, 'target vertices hit', `${covered} (${fmt((100 * covered) / res.n_target, 1)} %)`, 'covered');
  row(t, 'cache', `source ${res.cache.source}, target ${res.cache.target}`);
  const tm = $('timings');
  tm.replaceChildren();
  for (const [stage, ms] of Object.entries(res.timings_ms)) {
    row(tm, stage, `${fmt(ms, 1)} ms`, stage === 'total' ? 'total-ms' : null);
  }
  row(tm, 'round trip (browser)', `${fmt(roundTrip, 1)} ms`);
}

function sideInput(side) {
  const file = $(`${side}-file`).files[0];
  const id = $(`${side}-id`).value.trim();
  if (!file && !id) throw new Error(`choose a ${side} mesh file or enter the mesh id of an upload`);
  return { file, id };
}

async function run() {
  try {
    $('run').disabled = true;
    const inputs = SIDES.map(sideInput);
    setStatus('uploading', 'uploading');
    const ids = await Promise.all(inputs.map((s) => (s.file ? upload(s.file) : s.id)));
    SIDES.forEach((side, k) => {
      $(`${side}-id`).value = ids[k];
      $(`${side}-file`).value = '';
    });
    history.replaceState(null, '', `?source=${encodeURIComponent(ids[0])}&target=${encodeURIComponent(ids[1])}`);
    setStatus('loading', 'loading geometry');
    const geo = await Promise.all(ids.map(geometry));
    current = null;
    $('legend').hidden = true;
    if (renderer) geo.forEach((g, slot) => renderer.setMesh(slot, g.positions, g.faces));
    setStatus('matching', 'matching');
    const started = performance.now();
    const res = await api('/v1/match', {
      method: 'POST',
      headers: { 'content-type': 'application/json' },
      body: JSON.stringify({
        source: { mesh_id: ids[0] }, target: { mesh_id: ids[1] },
        options: { return: ['map', 'confidence'] },
      }),
    });
    const roundTrip = performance.now() - started;
    const map = res.target_from_source;
    if (!map || map.length !== geo[0].n || res.n_target !== geo[1].n) {
      throw new Error(`the match answered for ${res.n_source} -> ${res.n_target} vertices, `
        + `the geometry has ${geo[0].n} -> ${geo[1].n}`);
    }
    const source = positionColors(geo[0].positions);
    const target = pullThroughMap(source, 3, map, geo[1], [0.5, 0.5, 0.5]);
    const conf = pullThroughMap(res.confidence, 1, map, geo[1], [NaN]);
    const targetHeat = heat(conf.values);
    conf.values.forEach((v, j) => {
      if (Number.isNaN(v)) targetHeat.set([0.5, 0.5, 0.5], j * 3);
    });
    current = {
      colors: { source, target: target.values, sourceHeat: heat(res.confidence), targetHeat },
    };
    applyColors();
    showStats(res, geo, target.covered, roundTrip);
    setStatus('done', `matched in ${fmt(res.timings_ms.total, 0)} ms`);
  } catch (e) {
    setStatus('error', e.message);
  } finally {
    $('run').disabled = false;
    if (renderer) {
      const r = $('view').getBoundingClientRect();
      $('view').dataset.rect = [r.left, r.top, r.width, r.height].map(Math.round).join(',');
      $('view').dataset.dpr = String(window.devicePixelRatio || 1);
    }
  }
}

function recent() {
  try {
    return JSON.parse(localStorage.getItem(RECENT_KEY) || '[]');
  } catch (_) {
    return [];
  }
}

/// Keeps the last ten uploads as suggestions for the id fields.
function remember(id, name) {
  const list = [{ id, name }, ...recent().filter((r) => r.id !== id)].slice(0, 10);
  try {
    localStorage.setItem(RECENT_KEY, JSON.stringify(list));
  } catch (_) {
    // Storage may be off (private mode); suggestions are a convenience.
  }
  fillRecent();
}

function fillRecent() {
  const dl = $('recent');
  dl.replaceChildren();
  for (const r of recent()) {
    const o = document.createElement('option');
    o.value = r.id;
    o.label = r.name;
    dl.append(o);
  }
}

function main() {
  try {
    renderer = new Renderer($('view'));
    renderer.draw();
  } catch (e) {
    setStatus('error', `${e.message}; the match still runs and its numbers are shown`);
  }
  fillRecent();
  const params = new URLSearchParams(location.search);
  for (const side of SIDES) {
    if (params.get(side)) $(`${side}-id`).value = params.get(side);
  }
  if (params.get('confidence') === '1') $('confidence').checked = true;
  $('run').addEventListener('click', run);
  $('confidence').addEventListener('change', applyColors);
  $('link').addEventListener('change', () => {
    if (!renderer) return;
    renderer.linked = $('link').checked;
    if (renderer.linked) renderer.syncFrom(0);
  });
  if (document.body.dataset.state !== 'error') setStatus('idle', 'pick two meshes and press Match');
  if (params.get('autorun') === '1') run();
}

main();
