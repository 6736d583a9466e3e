/* placerec web console.
 *
 * One plain script, no framework and no build step: the server embeds this file and serves it
 * under a strict Content-Security-Policy (no inline script or style, no eval), so every element
 * is made with createElement and every text goes through textContent, never innerHTML.
 *
 * Layout of this file: DOM helpers, the api() helper and session, images, charts, then one
 * render function per route (places, place, query, jobs, settings, keys) and the router.
 */
'use strict';

const KEY_STORAGE = 'placerec.key';
const ROLE_RANK = { query: 1, robot: 2, admin: 3 };
const REVOKED_MESSAGE = 'The server refused this key (it may have been revoked). Sign in again.';
const REFUSED_MESSAGE = 'The server refused this key. Check it and try again.';
const NOT_KEPT_TEXT = 'raw frames not kept (keep_raw_frames = false)';
const FAILED_TEXT = 'image failed to load';
const IMAGE_CONCURRENCY = 6;

const session = { key: null, role: null, keyId: null, resumed: false };
let scope = null; // the current route's { controller, signal, cleanups }
const routeSignal = () => (scope ? scope.signal : AbortSignal.abort());

/* ---------- DOM helpers ---------- */

const $ = (selector, root = document) => root.querySelector(selector);

function append(el, children) {
  for (const child of children.flat(Infinity)) {
    if (child == null || child === false) continue;
    el.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return el;
}

// h('button', {class: 'btn', onclick: fn, dataset: {id: 3}}, 'text', child, ...)
// Null/false props are skipped; `value` is set last so a <select> has its options first.
function h(tag, props = {}, ...children) {
  const el = document.createElement(tag);
  let value;
  for (const [name, v] of Object.entries(props)) {
    if (v == null || v === false) continue;
    if (name === 'class') el.className = v;
    else if (name === 'text') el.textContent = v;
    else if (name === 'value') value = v;
    else if (name === 'dataset') for (const [k, d] of Object.entries(v)) el.dataset[k] = String(d);
    else if (name.startsWith('on')) el.addEventListener(name.slice(2), v);
    else el.setAttribute(name, v === true ? '' : String(v));
  }
  append(el, children);
  if (value !== undefined) el.value = String(value);
  return el;
}

const SVG_NS = 'http://www.w3.org/2000/svg';
function s(tag, attrs = {}, ...children) {
  const el = document.createElementNS(SVG_NS, tag);
  for (const [name, v] of Object.entries(attrs)) {
    if (v == null || v === false) continue;
    if (name === 'text') el.textContent = v;
    else el.setAttribute(name, String(v));
  }
  for (const child of children.flat(Infinity)) if (child) el.append(child);
  return el;
}

function card(title, ...children) {
  return h('section', { class: 'card' }, title ? h('h2', { class: 'card-title' }, title) : null, children);
}

function pageHeader(title, subtitle, ...extra) {
  return h('div', { class: 'page-header' },
    h('div', {}, h('h1', { class: 'page-title', tabindex: '-1' }, title),
      subtitle ? h('p', { class: 'muted page-subtitle' }, subtitle) : null),
    extra.length ? h('div', { class: 'page-actions' }, extra) : null);
}

function field(id, labelText, control, hint) {
  if (hint) control.setAttribute('aria-describedby', `${id}-hint`);
  return h('div', { class: 'field' }, h('label', { for: id }, labelText), control,
    hint ? h('small', { id: `${id}-hint`, class: 'hint' }, hint) : null);
}

function loading(text) {
  return h('div', { class: 'loading-note', role: 'status' }, h('span', { class: 'spinner', 'aria-hidden': 'true' }), text);
}

function emptyState(id, title, text) {
  return h('div', { id, class: 'empty-state' }, h('p', { class: 'empty-title' }, title), text ? h('p', { class: 'muted' }, text) : null);
}

function badge(text, kind) {
  return h('span', { class: `badge badge-${kind}` }, text);
}

function chips(labels) {
  return labels.length ? h('span', { class: 'chips' }, labels.map((l) => h('span', { class: 'chip' }, l))) : null;
}

function dl(id, rows) {
  return h('dl', { id, class: 'facts' }, rows.filter(Boolean).map(([k, v]) => [h('dt', {}, k), h('dd', {}, v)]));
}

/* ---------- formatting ---------- */

const fmtTime = (ms) => (ms == null ? '—' : new Date(ms).toLocaleString());
const pct = (x, digits = 0) => `${(x * 100).toFixed(digits)}%`;
const plural = (n, one, many = `${one}s`) => `${n} ${n === 1 ? one : many}`;

function num(x, digits = 3) {
  if (x == null || !Number.isFinite(x)) return '—';
  return String(Number(x.toFixed(digits)));
}

function fmtDuration(ms) {
  if (ms == null) return '—';
  if (ms < 1000) return `${Math.round(ms)} ms`;
  if (ms < 60000) return `${(ms / 1000).toFixed(1)} s`;
  return `${Math.floor(ms / 60000)} min ${Math.round((ms % 60000) / 1000)} s`;
}

function setTitle(title) {
  document.title = `${title} · placerec`;
}

function debounce(fn, ms) {
  let timer = null;
  const debounced = (...args) => {
    clearTimeout(timer);
    timer = setTimeout(() => fn(...args), ms);
  };
  debounced.cancel = () => clearTimeout(timer);
  return debounced;
}

function sleep(ms, signal) {
  return new Promise((resolve) => {
    const timer = setTimeout(resolve, ms);
    signal?.addEventListener('abort', () => { clearTimeout(timer); resolve(); }, { once: true });
  });
}

/* ---------- messages ---------- */

function showError(text) {
  $('#error-text').textContent = text;
  $('#error').hidden = false;
}

function clearError() {
  $('#error-text').textContent = '';
  $('#error').hidden = true;
}

function showMessage(text) {
  clearError();
  $('#message').textContent = text;
}

function clearMessages() {
  clearError();
  $('#message').textContent = '';
}

function isAbort(err) {
  return err?.name === 'AbortError';
}

// Every failure ends here: aborts (a route left) are silent, a 401 has already sent the user
// to the sign-in form, anything else shows its problem detail.
function reportError(err) {
  if (!err || isAbort(err)) return;
  if (err instanceof ApiError && err.status === 401) return;
  showError(err instanceof ApiError ? err.detail : `Something went wrong: ${err.message || err}`);
}

/* ---------- API ---------- */

class ApiError extends Error {
  constructor(status, problem = {}) {
    super(problem.detail || problem.title || `HTTP ${status}`);
    this.name = 'ApiError';
    this.status = status;
    this.type = problem.type || '';
    this.title = problem.title || '';
    this.detail = problem.detail || problem.title || `The server answered HTTP ${status}.`;
  }
}

async function problemOf(response) {
  let problem = {};
  try {
    const text = await response.text();
    problem = (response.headers.get('content-type') || '').includes('json') ? JSON.parse(text) : { detail: text.trim() };
  } catch {
    problem = {};
  }
  if (!problem.detail) problem.detail = `${response.status} ${response.statusText || 'error'}`.trim();
  return new ApiError(response.status, problem);
}

// fetch + bearer key + problem+json. `json` is sent as a JSON body, `body` as is (FormData,
// Blob); `raw` returns the Response (images, event streams) instead of parsed JSON.
async function api(path, { method = 'GET', json, body, signal, raw = false, headers = {} } = {}) {
  const key = session.key;
  const init = { method, signal, headers: { ...headers, Authorization: `Bearer ${key}` } };
  if (json !== undefined) {
    init.body = JSON.stringify(json);
    init.headers['Content-Type'] = 'application/json';
  } else if (body !== undefined) {
    init.body = body;
  }
  let response;
  try {
    response = await fetch(path, init);
  } catch (err) {
    if (isAbort(err)) throw err;
    throw new ApiError(0, { title: 'Network error', detail: `Could not reach the server (${err.message}).` });
  }
  if (response.status === 401) {
    // Only the key this request carried is dropped: a newer sign-in stays.
    if (key && key === session.key) onUnauthorized();
    throw await problemOf(response);
  }
  if (!response.ok) throw await problemOf(response);
  if (raw) return response;
  if (response.status === 204) return null;
  const text = await response.text();
  return text ? JSON.parse(text) : null;
}

const hasRole = (role) => (ROLE_RANK[session.role] || 0) >= ROLE_RANK[role];

/* ---------- session ---------- */

function onUnauthorized() {
  const message = session.role || session.resumed ? REVOKED_MESSAGE : REFUSED_MESSAGE;
  endSession();
  showSignin(message);
}

function endSession() {
  endScope();
  session.key = null;
  session.role = null;
  session.keyId = null;
  sessionStorage.removeItem(KEY_STORAGE);
  dropImages();
  $('#session').hidden = true;
  $('#nav').hidden = true;
  $('#nav-list').replaceChildren();
  $('#view').replaceChildren();
  document.body.classList.add('signed-out');
}

function showSignin(message) {
  clearMessages();
  $('#signin').hidden = false;
  $('#signin-message').textContent = message || '';
  $('#signin-key').value = '';
  setTitle('Sign in');
  $('#signin-key').focus();
}

async function startSession(key, resumed) {
  session.key = key;
  session.resumed = resumed;
  const submit = $('#signin-submit');
  submit.disabled = true;
  try {
    const me = await api('/v1/whoami');
    if (session.key !== key) return;
    sessionStorage.setItem(KEY_STORAGE, key);
    session.role = me.role;
    session.keyId = me.key_id;
  } catch (err) {
    if (!(err instanceof ApiError && err.status === 401)) {
      session.key = null;
      showSignin(`Could not sign in: ${err.detail || err.message}`);
    }
    return;
  } finally {
    submit.disabled = false;
  }
  $('#signin').hidden = true;
  $('#signin-message').textContent = '';
  document.body.classList.remove('signed-out');
  $('#session-role').textContent = session.role;
  $('#session-role').dataset.role = session.role;
  $('#session-key-id').textContent = `key #${session.keyId}`;
  $('#session').hidden = false;
  buildNav();
  route(false);
}

/* ---------- images ---------- */

// Frames need the Authorization header, so they are fetched here and shown as object URLs,
// one fetch per path (cached), at most IMAGE_CONCURRENCY at once.
const imageCache = new Map();
const objectUrls = new Set();
const imageQueue = [];
let imagesActive = 0;

const isNotKept = (err) => err instanceof ApiError && err.status === 404 && err.type.endsWith('frame-not-kept');

function loadImage(path) {
  if (!imageCache.has(path)) {
    const promise = new Promise((resolve, reject) => imageQueue.push({ path, resolve, reject }));
    imageCache.set(path, promise);
    // A frame that is not kept stays so; any other failure is tried again next time.
    promise.catch((err) => { if (!isNotKept(err)) imageCache.delete(path); });
    pumpImages();
  }
  return imageCache.get(path);
}

function pumpImages() {
  while (imagesActive < IMAGE_CONCURRENCY && imageQueue.length) {
    const job = imageQueue.shift();
    imagesActive += 1;
    api(job.path, { raw: true })
      .then((response) => response.blob())
      .then((blob) => {
        const url = URL.createObjectURL(blob);
        objectUrls.add(url);
        return url;
      })
      .then(job.resolve, job.reject)
      .finally(() => { imagesActive -= 1; pumpImages(); });
  }
}

function dropImages() {
  for (const url of objectUrls) URL.revokeObjectURL(url);
  objectUrls.clear();
  imageCache.clear();
}

function framePath(placeId, sceneId, frame, thumb) {
  return `/v1/places/${placeId}/scenes/${sceneId}/frames/${frame}${thumb ? '/thumbnail' : ''}`;
}

function setAspect(el, width, height) {
  if (width > 0 && height > 0) el.style.aspectRatio = `${width} / ${height}`;
}

function placeholder(kind, detail) {
  const text = kind === 'not-kept' ? NOT_KEPT_TEXT : kind === 'failed' ? FAILED_TEXT : detail;
  return h('div', {
    class: `frame-placeholder ${kind === 'failed' ? 'image-failed' : kind === 'not-kept' ? 'frame-not-kept' : 'frame-none'}`,
    role: 'img', 'aria-label': text, title: kind === 'failed' && detail ? detail : null,
  }, h('span', {}, text));
}

// A frame (or its thumbnail) in a box of the frame's aspect ratio, with optional region boxes
// [{region, label}] placed in percent of the uploaded frame so they scale with the image.
// `scene` is a Scene (its blobs and frame_sizes are used) or only an id.
function framePicture({ placeId, scene, frame = 0, thumb = false, boxes = [], alt = '', maxHeight = 0, cls = '' }) {
  const known = scene && typeof scene === 'object';
  const sceneId = known ? scene.id : scene;
  const size = known ? scene.frame_sizes?.[frame] : null;
  const box = h('div', { class: `frame ${cls}` });
  const fit = (w, hgt) => {
    setAspect(box, w, hgt);
    if (maxHeight && w > 0 && hgt > 0) box.style.maxWidth = `${Math.round((maxHeight * w) / hgt)}px`;
  };
  if (size) fit(size.width, size.height);
  if (sceneId == null) {
    box.append(placeholder('none', 'no scenes yet'));
    return box;
  }
  if (known && scene.blobs?.length === 0) {
    box.append(placeholder('not-kept'));
    return box;
  }
  box.classList.add('is-loading');
  box.setAttribute('aria-busy', 'true');
  const done = () => { box.classList.remove('is-loading'); box.removeAttribute('aria-busy'); };
  const fail = (kind, detail) => { done(); box.replaceChildren(placeholder(kind, detail)); };
  loadImage(framePath(placeId, sceneId, frame, thumb)).then((url) => {
    const img = h('img', { alt, src: url, decoding: 'async' });
    img.addEventListener('load', () => {
      done();
      if (!size) fit(img.naturalWidth, img.naturalHeight);
      // A thumbnail's pixels are not the frame's: without frame_sizes its boxes cannot be placed.
      const frameSize = size || (thumb ? null : { width: img.naturalWidth, height: img.naturalHeight });
      if (frameSize) drawBoxes(box, boxes, frameSize);
    });
    img.addEventListener('error', () => fail('failed'));
    box.append(img);
  }, (err) => fail(isNotKept(err) ? 'not-kept' : 'failed', err.detail || err.message));
  return box;
}

function placeRect(el, region, size) {
  el.style.left = `${(region.x / size.width) * 100}%`;
  el.style.top = `${(region.y / size.height) * 100}%`;
  el.style.width = `${(region.width / size.width) * 100}%`;
  el.style.height = `${(region.height / size.height) * 100}%`;
}

function drawBoxes(container, boxes, size) {
  for (const { region, label } of boxes) {
    const el = h('div', { class: 'region-box', title: label || null }, label ? h('span', { class: 'region-label' }, label) : null);
    placeRect(el, region, size);
    container.append(el);
  }
}

// Scenes of a place: the server answers an array; a page ({items, next_cursor}) is followed too.
async function listScenes(placeId, { signal, limit = 100 } = {}) {
  const scenes = [];
  let cursor = null;
  do {
    const params = new URLSearchParams({ limit: String(limit) });
    if (cursor) params.set('cursor', cursor);
    const data = await api(`/v1/places/${placeId}/scenes?${params}`, { signal });
    if (Array.isArray(data)) return data;
    scenes.push(...(data.items || []));
    cursor = limit > 1 ? data.next_cursor : null;
  } while (cursor);
  return scenes;
}

/* ---------- charts (plain SVG) ---------- */

function niceStep(span, count) {
  const raw = span / Math.max(1, count);
  const mag = 10 ** Math.floor(Math.log10(raw || 1));
  const norm = raw / mag;
  return (norm <= 1 ? 1 : norm <= 2 ? 2 : norm <= 5 ? 5 : 10) * mag;
}

// Round ticks from lo up to the first one at or above hi (so the last tick bounds the data).
function ticks(lo, hi, count = 5) {
  const step = niceStep(hi - lo, count);
  const out = [];
  const top = Math.ceil(hi / step - 1e-9) * step;
  for (let k = Math.ceil(lo / step - 1e-9); k * step <= top + step * 1e-9; k++) out.push(Number((k * step).toPrecision(12)));
  return out;
}

// An SVG with axes, grid and labels; returns scales into its plot area.
function chart({ id, cls = '', label, width = 640, height = 260, x, y, margin = {} }) {
  const m = { t: 16, r: 20, b: 46, l: 56, ...margin };
  const pw = width - m.l - m.r;
  const ph = height - m.t - m.b;
  const sx = (v) => m.l + ((v - x.domain[0]) / (x.domain[1] - x.domain[0] || 1)) * pw;
  const sy = (v) => m.t + ph - ((v - y.domain[0]) / (y.domain[1] - y.domain[0] || 1)) * ph;
  const svg = s('svg', { id, class: `chart ${cls}`, viewBox: `0 0 ${width} ${height}`, role: 'img', 'aria-label': label },
    s('title', { text: label }));
  const axes = s('g', { class: 'axes' });
  for (const t of y.ticks) {
    axes.append(s('line', { class: 'grid', x1: m.l, x2: m.l + pw, y1: sy(t), y2: sy(t) }),
      s('text', { class: 'tick', x: m.l - 8, y: sy(t) + 4, 'text-anchor': 'end', text: y.format(t) }));
  }
  for (const t of x.ticks || []) {
    axes.append(s('line', { class: 'tick-mark', x1: sx(t), x2: sx(t), y1: m.t + ph, y2: m.t + ph + 5 }),
      s('text', { class: 'tick', x: sx(t), y: m.t + ph + 18, 'text-anchor': 'middle', text: x.format(t) }));
  }
  axes.append(
    s('line', { class: 'axis', x1: m.l, x2: m.l + pw, y1: m.t + ph, y2: m.t + ph }),
    s('line', { class: 'axis', x1: m.l, x2: m.l, y1: m.t, y2: m.t + ph }),
    s('text', { class: 'axis-label', x: m.l + pw / 2, y: height - 8, 'text-anchor': 'middle', text: x.label }),
    s('text', { class: 'axis-label', x: 14, y: m.t + ph / 2, 'text-anchor': 'middle', transform: `rotate(-90 14 ${m.t + ph / 2})`, text: y.label }));
  svg.append(axes);
  return { svg, sx, sy, m, pw, ph };
}

function legend(items) {
  return h('ul', { class: 'legend' }, items.map(([cls, text]) => h('li', {}, h('span', { class: `swatch ${cls}`, 'aria-hidden': 'true' }), text)));
}

/* ---------- places list ---------- */

// Kept across visits, so "back" from a place returns to the same page and search.
const placesState = { q: '', cursor: null, stack: [] };

async function renderPlaces(view) {
  setTitle('Places');
  const search = h('input', { id: 'place-search', type: 'search', placeholder: 'Name or label', autocomplete: 'off', value: placesState.q });
  const list = h('ul', { id: 'places-list', class: 'place-list', 'aria-label': 'Places' });
  const first = h('button', { id: 'places-first', type: 'button', class: 'btn' }, '« First page');
  const prev = h('button', { id: 'places-prev', type: 'button', class: 'btn' }, '‹ Previous');
  const next = h('button', { id: 'places-next', type: 'button', class: 'btn' }, 'Next page ›');
  const info = h('span', { id: 'places-page-info', class: 'muted' });
  view.append(h('div', { class: 'page' },
    pageHeader('Places', 'Every place the robots have mapped, with its scenes and learned templates.'),
    h('div', { class: 'toolbar' }, h('div', { class: 'field field-grow' }, h('label', { for: 'place-search' }, 'Search places'), search)),
    h('section', { class: 'card card-flush' }, list),
    h('div', { class: 'pager' }, first, prev, info, next)));

  let seq = 0;
  const load = async () => {
    const mine = ++seq;
    list.setAttribute('aria-busy', 'true');
    if (!list.firstChild) list.append(h('li', { class: 'list-note' }, loading('Loading places…')));
    const params = new URLSearchParams({ limit: '20' });
    if (placesState.q) params.set('q', placesState.q);
    if (placesState.cursor) params.set('cursor', placesState.cursor);
    let data;
    try {
      data = await api(`/v1/places?${params}`, { signal: routeSignal() });
    } finally {
      if (mine === seq) list.removeAttribute('aria-busy');
    }
    if (mine !== seq) return; // a newer search answered first
    list.replaceChildren(...data.items.map(placeRow));
    if (!data.items.length) {
      list.append(h('li', { class: 'list-note' }, placesState.q
        ? emptyState('places-empty', `No place matches “${placesState.q}”.`, 'The search looks at names and labels, ignoring case.')
        : emptyState('places-empty', 'No places yet.', 'Robots create places with POST /v1/places and upload scenes to them.')));
    }
    const page = placesState.stack.length + 1;
    info.textContent = `Page ${page} · ${plural(data.items.length, 'place')}`;
    first.disabled = page === 1;
    prev.disabled = page === 1;
    next.disabled = !data.next_cursor;
    next.dataset.cursor = data.next_cursor || '';
  };
  const reload = () => load().catch(reportError);
  const onSearch = debounce(() => {
    placesState.q = search.value.trim();
    placesState.cursor = null;
    placesState.stack = [];
    reload();
  }, 250);
  scope.cleanups.push(onSearch.cancel);
  search.addEventListener('input', onSearch);
  next.addEventListener('click', () => {
    placesState.stack.push(placesState.cursor);
    placesState.cursor = next.dataset.cursor;
    reload();
  });
  prev.addEventListener('click', () => { placesState.cursor = placesState.stack.pop() ?? null; reload(); });
  first.addEventListener('click', () => { placesState.cursor = null; placesState.stack = []; reload(); });
  // Rows are links: Enter follows them natively; Space does too, as on a button.
  list.addEventListener('keydown', (e) => {
    const row = e.target.closest?.('.place-row');
    if (row && e.key === ' ') { e.preventDefault(); row.click(); }
  });
  await load();
}

function trainedBadge(place) {
  return place.model
    ? badge(`trained · ${plural(place.model.templates_kept, 'template')}`, 'ok')
    : badge('not trained', 'muted');
}

function placeRow(place) {
  const thumb = h('div', { class: 'place-thumb' }, h('div', { class: 'frame is-loading' }));
  placeThumbScene(place).then((scene) => {
    thumb.replaceChildren(framePicture({ placeId: place.id, scene: scene ? scene : null, thumb: true, alt: `${place.name}` }));
  }, (err) => thumb.replaceChildren(h('div', { class: 'frame' }, placeholder('failed', err.detail || err.message))));
  return h('li', {}, h('a', { class: 'place-row', href: `#/places/${place.id}`, dataset: { placeId: place.id } },
    thumb,
    h('div', { class: 'place-main' },
      h('span', { class: 'place-name' }, place.name),
      chips(place.labels),
      h('span', { class: 'place-meta muted' }, `#${place.id} · ${plural(place.scenes, 'scene')}`)),
    h('div', { class: 'place-status' },
      trainedBadge(place),
      place.dirty ? h('span', { class: 'badge badge-warn dirty-mark', title: 'New scenes await training' }, '● new scenes') : null)));
}

// The scene a place's thumbnail shows: its first kept template if trained, else its first
// scene. The Scene is read first (its blobs say whether a frame is kept), so a map without raw
// frames shows placeholders instead of a 404 per row.
async function placeThumbScene(place) {
  const kept = place.model?.kept_scene_ids?.[0];
  if (kept != null) return api(`/v1/places/${place.id}/scenes/${kept}`, { signal: routeSignal() });
  if (!place.scenes) return null;
  const [first] = await listScenes(place.id, { signal: routeSignal(), limit: 1 });
  return first || null;
}

/* ---------- place page ---------- */

async function renderPlace(view, idText) {
  const page = h('div', { id: 'place-page', class: 'page', dataset: { placeId: idText } }, loading('Loading place…'));
  view.append(page);
  setTitle(`Place #${idText}`);
  const [place, scenes] = await Promise.all([
    api(`/v1/places/${idText}`, { signal: routeSignal() }),
    listScenes(idText, { signal: routeSignal() }),
  ]);
  // Render time: from the data being here to the first frame painted with the new DOM.
  const started = performance.now();
  const ctx = placeContext(place, scenes);
  page.replaceChildren(...buildPlace(ctx));
  requestAnimationFrame(() => { page.dataset.renderMs = (performance.now() - started).toFixed(1); });
  setTitle(place.name);
}

function placeContext(place, scenes) {
  const model = place.model || null;
  const kept = model ? model.kept_scene_ids : [];
  const rho = new Map();
  if (model) model.scene_ids.forEach((id, i) => rho.set(id, model.rho[i]));
  return {
    place, scenes, model, rho,
    keptIds: kept,
    keptSet: new Set(kept),
    byId: new Map(scenes.map((sc) => [sc.id, sc])),
    mergedInto: new Map((model?.merged || []).map((m) => [m.scene, m.into])),
    overCap: new Set(model?.over_cap || []),
    canEdit: hasRole('robot'),
  };
}

function buildPlace(ctx) {
  const { place } = ctx;
  const header = h('div', { class: 'page-header' },
    h('div', {},
      h('p', { class: 'crumbs' }, h('a', { href: '#/places' }, 'Places'), ' / ', `#${place.id}`),
      h('h1', { class: 'page-title', tabindex: '-1' }, place.name),
      h('div', { class: 'place-badges' }, trainedBadge(place),
        place.dirty ? h('span', { class: 'badge badge-warn dirty-mark' }, '● new scenes await training') : null,
        badge(plural(place.scenes, 'scene'), 'muted'), chips(place.labels))));
  const modelCard = card('Model', modelFacts(ctx.model));
  if (!ctx.scenes.length) {
    return [header, h('div', { class: 'grid-2' }, modelCard,
      card('Scenes', emptyState('place-empty', 'No scenes uploaded yet for this place.',
        `Robots upload scenes with POST /v1/places/${place.id}/scenes; the place is trained once it has some.`))),
    annotationsCard(ctx)];
  }
  return [header,
    h('div', { class: 'grid-2' }, modelCard, card('Representativeness', rhoSection(ctx))),
    card('Scenes', sceneGroups(ctx)),
    annotationsCard(ctx)];
}

function modelFacts(model) {
  if (!model) return dl('model-facts', [['Model', 'Not trained yet: the place is trained by the next job after its scenes arrive.']]);
  return dl('model-facts', [
    ['Templates kept / scenes', `${model.templates_kept} / ${model.scenes}`],
    ['Lambda (λ)', num(model.lambda, 4)],
    ['Gamma (γ)', num(model.gamma, 3)],
    ['Iterations', String(model.iterations)],
    ['Final objective', model.final_objective == null ? '—' : Number(model.final_objective).toPrecision(6)],
    ['Trained at', fmtTime(model.trained_at_ms)],
    model.merged?.length ? ['Merged repeats', String(model.merged.length)] : null,
    model.over_cap?.length ? ['Over the scene cap', String(model.over_cap.length)] : null,
  ]);
}

// Bars of rho, largest first, with the gamma cut: LORS keeps the fewest top-rho scenes whose
// rho sum reaches gamma x total (src/solve/selection.rs), so the kept set is a prefix of this
// order and the cut is a threshold between the last kept and the first dropped bar.
function rhoSection(ctx) {
  const { model } = ctx;
  if (!model) return h('p', { class: 'muted' }, 'The chart of representativeness appears once the place is trained.');
  const bars = model.scene_ids.map((id, i) => ({ id, i, rho: model.rho[i] || 0, kept: ctx.keptSet.has(id) }))
    .sort((a, b) => b.rho - a.rho || a.i - b.i);
  const total = bars.reduce((sum, b) => sum + b.rho, 0);
  const keptSum = bars.filter((b) => b.kept).reduce((sum, b) => sum + b.rho, 0);
  const max = Math.max(...bars.map((b) => b.rho), 1e-9);
  const yt = ticks(0, max, 4);
  const c = chart({
    cls: 'rho-chart', label: `Representativeness of ${bars.length} scenes, kept templates highlighted`, height: 240,
    x: { domain: [0, bars.length], ticks: [], label: 'scenes, by rho (largest first)' },
    y: { domain: [0, yt[yt.length - 1]], ticks: yt, format: (t) => num(t, 3), label: 'rho' },
  });
  const step = c.pw / bars.length;
  const g = s('g', { class: 'bars' });
  bars.forEach((b, k) => {
    const top = c.sy(b.rho);
    const scene = ctx.byId.get(b.id);
    g.append(s('rect', {
      class: `rho-bar${b.kept ? ' kept' : ''}`, 'data-scene-id': b.id, 'data-kept': String(b.kept),
      x: c.m.l + k * step + step * 0.15, width: Math.max(1, step * 0.7), y: top, height: Math.max(0, c.m.t + c.ph - top),
    }, s('title', { text: `scene #${b.id}${scene ? ` (${scene.condition})` : ''}: rho ${num(b.rho, 4)}${b.kept ? ', template' : ''}` })));
    if (bars.length <= 24) {
      g.append(s('text', { class: 'tick', x: c.m.l + (k + 0.5) * step, y: c.m.t + c.ph + 16, 'text-anchor': 'middle', text: `#${b.id}` }));
    }
  });
  c.svg.append(g);
  const kept = bars.filter((b) => b.kept);
  const dropped = bars.filter((b) => !b.kept);
  if (kept.length) {
    const lowKept = Math.min(...kept.map((b) => b.rho));
    const highDropped = dropped.length ? Math.max(...dropped.map((b) => b.rho)) : 0;
    const cut = dropped.length ? (lowKept + highDropped) / 2 : lowKept;
    c.svg.append(s('line', { class: 'gamma-cut', x1: c.m.l, x2: c.m.l + c.pw, y1: c.sy(cut), y2: c.sy(cut) },
      s('title', { text: `gamma cut at rho ≈ ${num(cut, 4)}` })),
    s('text', { class: 'cut-label', x: c.m.l + c.pw - 4, y: c.sy(cut) - 6, 'text-anchor': 'end', text: `γ cut (γ = ${num(model.gamma, 2)})` }));
  }
  return h('div', { class: 'chart-wrap' }, c.svg,
    legend([['swatch-kept', 'template (kept)'], ['swatch-dropped', 'not kept'], ['swatch-cut', 'gamma cut']]),
    h('p', { class: 'caption' }, rhoCaption(model, kept.length, bars.length, total, keptSum)));
}

function rhoCaption(model, keptCount, count, total, keptSum) {
  const rule = 'LORS scores each scene by its representativeness ρ (the ℓ1 norm of its row of W: how much the '
    + 'other scenes are reconstructed from it). Sorted by ρ, largest first, it keeps the fewest scenes whose ρ sum '
    + 'reaches γ × the total ρ; a scene with ρ = 0 is never kept. The dashed line is that cut: the bars above it are the templates.';
  let here;
  if (model.lambda === 0) here = 'With λ = 0 there is no sparsity, so every scene is kept.';
  else if (total <= 0) here = 'Every ρ vanished, so the one scene most similar to the others (largest Gram row sum) is kept.';
  else here = `Here γ = ${num(model.gamma, 2)}: the ${plural(keptCount, 'kept scene')} ${keptCount === 1 ? 'covers' : 'cover'} ${pct(keptSum / total, 1)} of the total ρ `
    + `(at least ${pct(model.gamma, 1)} needed), out of ${plural(count, 'solved scene')}.`;
  const left = [];
  if (model.merged?.length) left.push(`${plural(model.merged.length, 'repeat')} merged into a near-identical scene`);
  if (model.over_cap?.length) left.push(`${model.over_cap.length} over the lors.max_scenes cap`);
  return `${rule} ${here}${left.length ? ` Scenes left out of the solve have no bar: ${left.join(', ')}.` : ''}`;
}

function sceneGroups(ctx) {
  const groups = new Map();
  for (const scene of ctx.scenes) {
    if (!groups.has(scene.condition)) groups.set(scene.condition, []);
    groups.get(scene.condition).push(scene);
  }
  const viewer = h('dialog', { id: 'scene-viewer', class: 'viewer', 'aria-labelledby': 'scene-viewer-title' });
  const wrap = h('div', { class: 'scene-groups' },
    legend([['swatch-kept', 'template: kept by LORS and matched against queries'], ['swatch-dropped', 'other scene']]));
  for (const [condition, scenes] of groups) {
    const templates = scenes.filter((sc) => ctx.keptSet.has(sc.id)).length;
    wrap.append(h('section', { class: 'scene-group', dataset: { condition } },
      h('h3', { class: 'group-title' }, condition, h('span', { class: 'muted' }, ` · ${plural(scenes.length, 'scene')}${templates ? ` · ${plural(templates, 'template')}` : ''}`)),
      h('div', { class: 'scene-grid' }, scenes.map((sc) => sceneCard(ctx, sc, viewer)))));
  }
  wrap.append(viewer);
  return wrap;
}

function sceneCard(ctx, scene, viewer) {
  const kept = ctx.keptSet.has(scene.id);
  const rho = ctx.rho.get(scene.id);
  const notes = [];
  if (rho != null) notes.push(`ρ ${num(rho, 3)}`);
  if (ctx.mergedInto.has(scene.id)) notes.push(`repeat of #${ctx.mergedInto.get(scene.id)}`);
  if (ctx.overCap.has(scene.id)) notes.push('over cap');
  if (ctx.model && rho == null && !ctx.mergedInto.has(scene.id) && !ctx.overCap.has(scene.id)) notes.push('not trained yet');
  const open = h('button', { type: 'button', class: 'scene-open', 'aria-label': `Open scene #${scene.id} (${scene.condition})` },
    framePicture({ placeId: ctx.place.id, scene, thumb: true, alt: `Scene #${scene.id}, ${scene.condition}` }));
  open.addEventListener('click', () => openSceneViewer(ctx, scene, viewer));
  return h('article', { class: `scene-card${kept ? ' is-kept' : ''}`, dataset: { sceneId: scene.id, kept: String(kept) } },
    open,
    kept ? h('span', { class: 'badge badge-template' }, 'template') : null,
    h('p', { class: 'scene-caption' },
      h('strong', { class: 'scene-id' }, `#${scene.id}`),
      h('span', { class: 'muted' }, ` · ${plural(scene.frames, 'frame')}`),
      notes.length ? h('span', { class: 'muted scene-notes' }, notes.join(' · ')) : null,
      scene.captured_at ? h('span', { class: 'muted small scene-time' }, scene.captured_at) : null));
}

// Every frame of one scene at full size, with the regions of the annotations that point at it.
function openSceneViewer(ctx, scene, viewer) {
  const close = h('button', { type: 'button', class: 'btn', id: 'scene-viewer-close' }, 'Close');
  close.addEventListener('click', () => viewer.close());
  const frames = [];
  for (let f = 0; f < scene.frames; f++) {
    const boxes = ctx.place.annotations
      .filter((a) => a.region && regionScene(ctx, a.region) === scene.id && a.region.frame === f)
      .map((a) => ({ region: a.region, label: a.text }));
    frames.push(h('figure', { class: 'viewer-frame' },
      framePicture({ placeId: ctx.place.id, scene, frame: f, boxes, alt: `Scene #${scene.id}, frame ${f}`, maxHeight: 420 }),
      h('figcaption', { class: 'muted' }, `Frame ${f}${scene.frame_sizes?.[f] ? ` · ${scene.frame_sizes[f].width} × ${scene.frame_sizes[f].height} px` : ''}`)));
  }
  viewer.replaceChildren(h('div', { class: 'viewer-head' },
    h('h2', { id: 'scene-viewer-title' }, `Scene #${scene.id} · ${scene.condition}`), close),
  h('p', { class: 'muted' }, `${ctx.keptSet.has(scene.id) ? 'Template. ' : ''}Uploaded ${fmtTime(scene.created_at_ms)}${scene.captured_at ? `, captured ${scene.captured_at}` : ''}.`),
  h('div', { class: 'viewer-frames' }, frames));
  viewer.showModal();
}

// The scene a region is drawn on: its own, or (scene null: "any template") the first template.
function regionScene(ctx, region) {
  if (region.scene != null) return region.scene;
  return ctx.keptIds[0] ?? ctx.scenes[0]?.id ?? null;
}

function describeRegion(region) {
  if (!region) return 'No region';
  const where = region.scene == null ? 'any template' : `scene #${region.scene}`;
  return `${where}, frame ${region.frame ?? 0}: x ${region.x}, y ${region.y}, ${region.width} × ${region.height} px`;
}

/* ---------- annotations ---------- */

function annotationsCard(ctx) {
  const list = h('ul', { id: 'annotations', class: 'annotation-list' });
  const section = card('Annotations');
  const reload = async () => {
    ctx.place.annotations = await api(`/v1/places/${ctx.place.id}/annotations`, { signal: routeSignal() });
    renderAnnotationList(ctx, list, actions);
  };
  const editor = ctx.canEdit ? annotationEditor(ctx, reload) : null;
  const actions = {
    edit: (a) => editor.open(a),
    remove: async (a) => {
      await api(`/v1/places/${ctx.place.id}/annotations/${a.id}`, { method: 'DELETE', signal: routeSignal() });
      showMessage(`Annotation “${a.text}” deleted.`);
      await reload();
    },
  };
  if (editor) {
    const create = h('button', { id: 'annotation-new', type: 'button', class: 'btn btn-primary' }, '+ New annotation');
    create.addEventListener('click', () => editor.open(null));
    section.querySelector('.card-title').after(h('p', { class: 'muted' },
      'What an AR client shows when it recognises this place. A region ties an annotation to a rectangle of one frame.'), create, editor.el);
  }
  section.append(list);
  renderAnnotationList(ctx, list, actions);
  return section;
}

function renderAnnotationList(ctx, list, actions) {
  const items = ctx.place.annotations;
  list.replaceChildren(...items.map((a) => annotationItem(ctx, a, actions)));
  if (!items.length) list.append(h('li', { class: 'list-note' }, emptyState('annotations-empty', 'No annotations yet.', ctx.canEdit ? 'Add one with “New annotation”.' : null)));
}

function annotationItem(ctx, a, actions) {
  const sceneId = a.region ? regionScene(ctx, a.region) : null;
  const scene = sceneId != null ? ctx.byId.get(sceneId) : null;
  const media = scene
    ? framePicture({ placeId: ctx.place.id, scene, frame: a.region.frame ?? 0, boxes: [{ region: a.region, label: a.text }], alt: `Region of “${a.text}”`, maxHeight: 220 })
    : null;
  const body = h('div', { class: 'annotation-body' },
    h('p', { class: 'annotation-text' }, a.text),
    h('p', { class: 'muted small annotation-region' }, describeRegion(a.region)),
    h('pre', { class: 'annotation-payload' }, JSON.stringify(a.payload ?? {}, null, 2)),
    h('p', { class: 'muted small' }, `#${a.id} · added ${fmtTime(a.created_at_ms)}`));
  if (ctx.canEdit) body.append(annotationActions(a, actions));
  return h('li', { class: `annotation${media ? '' : ' no-media'}`, dataset: { annotationId: a.id } },
    media ? h('div', { class: 'annotation-media' }, media) : null, body);
}

// Edit / Delete, where Delete turns into an inline "Really delete? Yes / No" (no dialogs).
function annotationActions(a, actions) {
  const box = h('div', { class: 'row-actions' });
  const idle = () => {
    const edit = h('button', { type: 'button', class: 'btn btn-small annotation-edit', 'aria-label': `Edit “${a.text}”` }, 'Edit');
    const del = h('button', { type: 'button', class: 'btn btn-small btn-danger-quiet annotation-delete', 'aria-label': `Delete “${a.text}”` }, 'Delete');
    edit.addEventListener('click', () => actions.edit(a));
    del.addEventListener('click', confirming);
    box.replaceChildren(edit, del);
  };
  const confirming = () => {
    const yes = h('button', { type: 'button', class: 'btn btn-small btn-danger annotation-delete-confirm' }, 'Yes, delete');
    const no = h('button', { type: 'button', class: 'btn btn-small annotation-delete-cancel' }, 'No');
    yes.addEventListener('click', () => {
      yes.disabled = true;
      actions.remove(a).catch((err) => { reportError(err); idle(); });
    });
    no.addEventListener('click', idle);
    box.replaceChildren(h('span', { class: 'confirm-text' }, 'Really delete?'), yes, no);
    no.focus();
  };
  idle();
  return box;
}

function payloadProblem(text) {
  if (!text.trim()) return null; // blank means {}
  let value;
  try {
    value = JSON.parse(text);
  } catch (err) {
    return `Not valid JSON: ${err.message}`;
  }
  if (value === null || typeof value !== 'object' || Array.isArray(value)) return 'The payload must be a JSON object, like {"url": "https://…"}.';
  return null;
}

// The create/edit form: text, payload, and a region drawn on a frame (pointer drag) or typed.
function annotationEditor(ctx, onSaved) {
  const usable = ctx.scenes.filter((sc) => sc.blobs?.length);
  // Kept templates first (in their rho order), then the rest as uploaded.
  usable.sort((a, b) => rank(ctx, a) - rank(ctx, b));
  const title = h('h3', { id: 'annotation-form-title' }, 'New annotation');
  const text = h('input', { id: 'annotation-text', type: 'text', required: true, maxlength: '4096', autocomplete: 'off' });
  const payload = h('textarea', { id: 'annotation-payload', rows: '6', spellcheck: 'false', 'aria-describedby': 'annotation-payload-error' });
  const payloadError = h('p', { id: 'annotation-payload-error', class: 'field-error', 'aria-live': 'polite' });
  const save = h('button', { id: 'annotation-save', type: 'submit', class: 'btn btn-primary' }, 'Save annotation');
  const cancel = h('button', { id: 'annotation-cancel', type: 'button', class: 'btn' }, 'Cancel');
  const region = usable.length ? regionEditor(ctx, usable) : null;
  const form = h('form', { id: 'annotation-form', class: 'annotation-form form', hidden: true, novalidate: true },
    title,
    h('div', { class: 'annotation-form-grid' },
      h('div', { class: 'form-col' },
        field('annotation-text', 'Text', text, 'Shown to the AR user, e.g. “Fire exit”.'),
        h('div', { class: 'field' }, h('label', { for: 'annotation-payload' }, 'Payload (JSON object)'), payload, payloadError)),
      region ? region.el : h('p', { class: 'muted form-col', id: 'region-unavailable' },
        'No scene of this place keeps raw frames, so no region can be drawn; the annotation can still be saved without one.')),
    h('div', { class: 'form-actions' }, save, cancel));
  let editing = null;

  const validate = () => {
    const problem = payloadProblem(payload.value);
    payloadError.textContent = problem || '';
    payload.setAttribute('aria-invalid', problem ? 'true' : 'false');
    save.disabled = Boolean(problem);
    return !problem;
  };
  payload.addEventListener('input', validate);
  cancel.addEventListener('click', () => { form.hidden = true; });
  form.addEventListener('submit', (e) => {
    e.preventDefault();
    if (!validate()) return;
    if (!text.value.trim()) {
      showError('An annotation needs a text.');
      text.focus();
      return;
    }
    const body = { text: text.value.trim(), payload: payload.value.trim() ? JSON.parse(payload.value) : {} };
    const r = region?.value();
    if (r) body.region = r;
    else if (editing) body.region = null; // PATCH: null removes a stored region
    const path = `/v1/places/${ctx.place.id}/annotations${editing ? `/${editing.id}` : ''}`;
    save.disabled = true;
    api(path, { method: editing ? 'PATCH' : 'POST', json: body, signal: routeSignal() })
      .then(async () => {
        form.hidden = true;
        showMessage(`Annotation “${body.text}” saved.`);
        await onSaved();
      })
      .catch(reportError)
      .finally(() => { save.disabled = false; validate(); });
  });

  const open = (annotation) => {
    editing = annotation;
    title.textContent = annotation ? `Edit annotation #${annotation.id}` : 'New annotation';
    text.value = annotation ? annotation.text : '';
    payload.value = annotation ? JSON.stringify(annotation.payload ?? {}, null, 2) : '{}';
    region?.reset(annotation?.region || null);
    validate();
    form.hidden = false;
    form.scrollIntoView({ block: 'nearest' });
    text.focus();
  };
  return { el: form, open };
}

function rank(ctx, scene) {
  const k = ctx.keptIds.indexOf(scene.id);
  return k >= 0 ? k : ctx.keptIds.length + ctx.scenes.indexOf(scene);
}

function regionEditor(ctx, scenes) {
  const sceneSelect = h('select', { id: 'annotation-scene' }, scenes.map((sc) =>
    h('option', { value: sc.id }, `#${sc.id} · ${sc.condition}${ctx.keptSet.has(sc.id) ? ' · template' : ''}`)));
  const frameSelect = h('select', { id: 'annotation-frame' });
  const rect = h('div', { id: 'region-rect', hidden: true });
  // Pointer-only surface; the number fields below are its keyboard and screen-reader equivalent.
  const surface = h('div', { id: 'region-canvas', 'aria-hidden': 'true' }, rect);
  const stage = h('div', { class: 'region-stage' });
  const coords = h('p', { id: 'region-coords', class: 'region-coords', 'aria-live': 'polite' });
  const inputs = {};
  for (const [key, label] of [['x', 'x'], ['y', 'y'], ['w', 'width'], ['h', 'height']]) {
    inputs[key] = h('input', { id: `region-${key}`, type: 'number', min: '0', step: '1', inputmode: 'numeric' });
    inputs[key].dataset.label = label;
  }
  const clear = h('button', { id: 'region-clear', type: 'button', class: 'btn btn-small' }, 'Clear region');
  const el = h('fieldset', { class: 'region-editor form-col' },
    h('legend', {}, 'Region (optional)'),
    h('div', { class: 'field-row' }, field('annotation-scene', 'Scene', sceneSelect), field('annotation-frame', 'Frame', frameSelect)),
    stage, coords,
    h('div', { class: 'field-row region-numbers' },
      Object.entries(inputs).map(([key, input]) => field(`region-${key}`, input.dataset.label, input)), clear),
    h('p', { class: 'hint' }, 'Drag on the frame with a mouse, pen or finger, or type the rectangle in pixels of the uploaded frame.'));

  let size = null; // {width, height} of the chosen frame, in uploaded pixels
  let r = { x: 0, y: 0, width: 0, height: 0 };
  const present = () => r.width > 0 && r.height > 0;
  const clamp = (v, hi) => Math.max(0, Math.min(hi, Math.round(Number.isFinite(v) ? v : 0)));
  const fitRegion = () => {
    if (!size) return;
    r.x = clamp(r.x, size.width);
    r.y = clamp(r.y, size.height);
    r.width = clamp(r.width, size.width - r.x);
    r.height = clamp(r.height, size.height - r.y);
  };
  const show = ({ writeInputs = true } = {}) => {
    rect.hidden = !(present() && size);
    if (present() && size) placeRect(rect, r, size);
    const frameText = size ? ` (frame ${size.width} × ${size.height} px)` : '';
    coords.textContent = present()
      ? `x ${r.x}, y ${r.y}, width ${r.width}, height ${r.height}${frameText}`
      : `No region: drag on the frame or type x, y, width and height.${frameText}`;
    if (writeInputs) {
      inputs.x.value = present() ? r.x : '';
      inputs.y.value = present() ? r.y : '';
      inputs.w.value = present() ? r.width : '';
      inputs.h.value = present() ? r.height : '';
    }
    if (size) {
      inputs.x.max = inputs.w.max = size.width;
      inputs.y.max = inputs.h.max = size.height;
    }
  };

  const scene = () => scenes.find((sc) => String(sc.id) === sceneSelect.value);
  const loadFrame = () => {
    const sc = scene();
    const frame = Number(frameSelect.value) || 0;
    size = sc.frame_sizes?.[frame] || null;
    const picture = framePicture({ placeId: ctx.place.id, scene: sc, frame, alt: `Scene #${sc.id}, frame ${frame}`, maxHeight: 420, cls: 'region-frame' });
    // Without frame_sizes the frame's own pixels give the size once it has loaded.
    picture.addEventListener('load', (e) => {
      if (!size && e.target.naturalWidth) { size = { width: e.target.naturalWidth, height: e.target.naturalHeight }; fitRegion(); show(); }
    }, true);
    picture.append(surface);
    stage.replaceChildren(picture);
    fitRegion();
    show();
  };
  const fillFrames = (selected = 0) => {
    const sc = scene();
    frameSelect.replaceChildren(...Array.from({ length: sc.frames }, (_, f) => h('option', { value: f }, `Frame ${f}`)));
    frameSelect.value = String(Math.min(selected, sc.frames - 1));
  };
  sceneSelect.addEventListener('change', () => { fillFrames(); loadFrame(); });
  frameSelect.addEventListener('change', loadFrame);

  // Pointer drawing, in uploaded-frame pixels, clamped to the frame.
  let start = null;
  const toFrame = (e) => {
    const box = surface.getBoundingClientRect();
    return {
      x: Math.max(0, Math.min(size.width, ((e.clientX - box.left) / box.width) * size.width)),
      y: Math.max(0, Math.min(size.height, ((e.clientY - box.top) / box.height) * size.height)),
    };
  };
  const spanTo = (p) => {
    const x0 = Math.round(Math.min(start.x, p.x));
    const y0 = Math.round(Math.min(start.y, p.y));
    r = { x: x0, y: y0, width: Math.round(Math.max(start.x, p.x)) - x0, height: Math.round(Math.max(start.y, p.y)) - y0 };
    fitRegion();
    show();
  };
  surface.addEventListener('pointerdown', (e) => {
    if (!size || (e.pointerType === 'mouse' && e.button !== 0)) return;
    e.preventDefault();
    surface.setPointerCapture(e.pointerId);
    start = toFrame(e);
    spanTo(start);
  });
  surface.addEventListener('pointermove', (e) => { if (start) spanTo(toFrame(e)); });
  const end = () => { start = null; };
  surface.addEventListener('pointerup', end);
  surface.addEventListener('pointercancel', end);

  // Typing updates the drawing at once; the clamped numbers are written back on change.
  const fromInputs = () => {
    r = { x: Number(inputs.x.value), y: Number(inputs.y.value), width: Number(inputs.w.value), height: Number(inputs.h.value) };
    fitRegion();
  };
  for (const input of Object.values(inputs)) {
    input.addEventListener('input', () => { fromInputs(); show({ writeInputs: false }); });
    input.addEventListener('change', () => { fromInputs(); if (present()) show(); else show({ writeInputs: false }); });
  }
  clear.addEventListener('click', () => { r = { x: 0, y: 0, width: 0, height: 0 }; show(); });

  const reset = (region) => {
    const wanted = region?.scene != null && scenes.some((sc) => sc.id === region.scene) ? region.scene : scenes[0].id;
    sceneSelect.value = String(wanted);
    fillFrames(region?.frame ?? 0);
    r = region ? { x: region.x, y: region.y, width: region.width, height: region.height } : { x: 0, y: 0, width: 0, height: 0 };
    loadFrame();
  };
  const value = () => (present() ? { scene: Number(sceneSelect.value), frame: Number(frameSelect.value) || 0, ...r } : null);
  return { el, reset, value };
}

/* ---------- query tester ---------- */

const REASONS = {
  below_confidence: 'The best place’s calibrated confidence is below what the target precision needs.',
  below_threshold: 'The best cosine is below the threshold (or the image has no features to compare).',
  below_margin: 'The best place does not lead the runner-up by the margin.',
  empty_index: 'The map has no trained templates yet.',
  no_panorama_places: 'A 360° query, but the map has no panorama templates.',
};

async function renderQuery(view) {
  setTitle('Query');
  const file = h('input', { id: 'query-file', type: 'file', accept: 'image/jpeg,image/png' });
  const topK = h('input', { id: 'query-top-k', type: 'number', min: '1', max: '50', step: '1', placeholder: 'server default' });
  const drop = h('div', { id: 'query-drop', class: 'dropzone' },
    h('p', { class: 'drop-title' }, 'Drop a JPEG or PNG here'),
    h('p', { class: 'muted' }, 'or choose a file, or take a photo with the camera'),
    h('div', { class: 'drop-controls' }, h('label', { for: 'query-file', class: 'file-label' }, 'Query image (JPEG or PNG)'), file));
  const camera = h('div', { class: 'camera', hidden: true });
  const controls = [field('query-top-k', 'Places to rank (top_k)', topK, '1 to 50; the best place plus alternatives.')];
  if (navigator.mediaDevices?.getUserMedia) {
    const start = h('button', { id: 'query-camera', type: 'button', class: 'btn' }, 'Use camera');
    start.addEventListener('click', () => startCamera(camera, (blob) => runQuery(blob, 'camera.jpg')).catch(reportError));
    drop.querySelector('.drop-controls').append(start);
  }
  const previewImg = h('img', { id: 'query-preview', alt: 'The query image' });
  const previewCaption = h('figcaption', { class: 'muted' }, 'Query image');
  const templateSlot = h('figure', { class: 'compare-figure', id: 'query-template-figure' });
  const compare = h('div', { class: 'query-compare', hidden: true },
    h('figure', { class: 'compare-figure' }, h('div', { class: 'frame frame-contain' }, previewImg), previewCaption),
    templateSlot);
  const result = h('div', { id: 'query-result-slot' });
  view.append(h('div', { class: 'page' },
    pageHeader('Query tester', 'Send an image as an AR client would and see which place the service recognises.'),
    h('div', { class: 'query-input' }, card('Image', drop, camera), card('Options', controls)),
    compare, result));

  let previewUrl = null;
  scope.cleanups.push(() => { if (previewUrl) URL.revokeObjectURL(previewUrl); });
  const runQuery = async (blob, name) => {
    if (!['image/jpeg', 'image/png'].includes(blob.type)) {
      showError(`Only JPEG or PNG images can be queried (this file is ${blob.type || 'of an unknown type'}).`);
      return;
    }
    clearMessages();
    if (previewUrl) URL.revokeObjectURL(previewUrl);
    previewUrl = URL.createObjectURL(blob);
    previewImg.src = previewUrl;
    previewImg.onload = () => {
      setAspect(previewImg.parentElement, previewImg.naturalWidth, previewImg.naturalHeight);
      previewCaption.textContent = `Query image · ${name} · ${previewImg.naturalWidth} × ${previewImg.naturalHeight} px`;
    };
    compare.hidden = false;
    templateSlot.replaceChildren(h('div', { class: 'frame is-loading' }), h('figcaption', { class: 'muted' }, 'Matching…'));
    result.replaceChildren(loading('Matching…'));
    const form = new FormData();
    form.append('frame', blob, name);
    const params = new URLSearchParams();
    if (topK.value) params.set('top_k', topK.value);
    const t0 = performance.now();
    let answer;
    try {
      answer = await api(`/v1/query${params.toString() ? `?${params}` : ''}`, { method: 'POST', body: form, signal: routeSignal() });
    } catch (err) {
      result.replaceChildren();
      templateSlot.replaceChildren();
      throw err;
    }
    const roundTrip = performance.now() - t0;
    const details = queryAnswer(answer, roundTrip);
    result.replaceChildren(details);
    templateSlot.replaceChildren(...(await templateFigure(answer, details.querySelector('#query-annotations'))));
  };
  const take = (f) => { if (f) runQuery(f, f.name || 'image').catch(reportError); };
  file.addEventListener('change', () => take(file.files[0]));
  drop.addEventListener('dragover', (e) => { e.preventDefault(); drop.classList.add('dragging'); });
  drop.addEventListener('dragleave', () => drop.classList.remove('dragging'));
  drop.addEventListener('drop', (e) => {
    e.preventDefault();
    drop.classList.remove('dragging');
    take(e.dataTransfer?.files?.[0]);
  });
}

async function startCamera(container, onCapture) {
  const stream = await navigator.mediaDevices.getUserMedia({ video: { facingMode: 'environment' }, audio: false });
  const stop = () => { stream.getTracks().forEach((t) => t.stop()); container.hidden = true; container.replaceChildren(); };
  scope.cleanups.push(stop);
  const video = h('video', { id: 'query-video', autoplay: true, playsinline: true, muted: true, 'aria-label': 'Camera preview' });
  video.srcObject = stream;
  const capture = h('button', { id: 'query-capture', type: 'button', class: 'btn btn-primary' }, 'Capture and query');
  const close = h('button', { id: 'query-camera-stop', type: 'button', class: 'btn' }, 'Stop camera');
  capture.addEventListener('click', () => {
    const canvas = document.createElement('canvas');
    canvas.width = video.videoWidth;
    canvas.height = video.videoHeight;
    if (!canvas.width) { showError('The camera has not delivered a frame yet.'); return; }
    canvas.getContext('2d').drawImage(video, 0, 0);
    canvas.toBlob((blob) => { if (blob) onCapture(blob).catch(reportError); }, 'image/jpeg', 0.9);
  });
  close.addEventListener('click', stop);
  container.replaceChildren(video, h('div', { class: 'form-actions' }, capture, close));
  container.hidden = false;
}

function queryAnswer(answer, roundTrip) {
  const matched = answer.status === 'match' && answer.place;
  const place = answer.place;
  const head = h('div', { class: 'result-head' },
    h('span', { class: `status-pill status-${matched ? 'match' : 'unknown'}` }, matched ? 'Match' : 'Unknown'),
    matched
      ? h('h2', {}, h('a', { id: 'query-place', href: `#/places/${place.id}`, dataset: { placeId: place.id } }, place.name),
        h('span', { class: 'muted' }, ` #${place.id}`))
      : h('h2', {}, 'No place recognised'));
  const facts = matched
    ? dl('query-facts', [
      ['Confidence', h('span', { id: 'query-confidence', title: place.confidence_kind === 'calibrated'
        ? 'The probability that this answer is right, learned from the map’s leave-one-out queries.'
        : 'A heuristic from the cosine and the lead over the runner-up (no calibration in use).' },
      `${pct(place.confidence, 0)} `, h('span', { class: 'muted' }, `(${place.confidence_kind})`))],
      ['Cosine', num(place.cosine, 4)],
      ['Score', num(place.score, 4)],
      place.heading_deg != null ? ['Heading', `${num(place.heading_deg, 1)}° (± ${num(place.heading_resolution_deg, 1)}°)`] : null,
    ])
    : h('p', { id: 'query-reason', class: 'reason' }, REASONS[answer.reason] || 'The answer is unknown.', ' ',
      h('code', {}, answer.reason || 'unknown'));
  const alternatives = h('ol', { id: 'query-alternatives', class: 'alt-list' },
    !matched && answer.closest ? h('li', { class: 'closest', dataset: { placeId: answer.closest.id } },
      'Closest: ', h('a', { href: `#/places/${answer.closest.id}` }, answer.closest.name), h('span', { class: 'muted' }, ` · score ${num(answer.closest.score, 4)}`)) : null,
    answer.alternatives.map((alt) => h('li', { dataset: { placeId: alt.id } },
      h('a', { href: `#/places/${alt.id}` }, alt.name), h('span', { class: 'muted' }, ` · score ${num(alt.score, 4)}`))));
  if (!alternatives.children.length) alternatives.append(h('li', { class: 'muted' }, 'No other place was ranked.'));
  const t = answer.timing;
  const timing = dl('query-timing', [
    ['Decode', `${num(t.decode_ms, 2)} ms`],
    ['Match', `${num(t.match_ms, 2)} ms`],
    t.rerank && t.rerank !== 'none' ? ['Re-rank', `${t.rerank}: ${num(t.rerank_ms, 2)} ms over ${plural(t.reranked_places, 'place')}`] : null,
    ['Server total', `${num(t.total_ms, 2)} ms`],
    ['Scan', t.scan],
    ['Round trip (browser)', h('span', { id: 'query-rtt' }, `${num(roundTrip, 1)} ms`)],
  ]);
  return h('section', { id: 'query-result', class: 'card result', dataset: { status: answer.status } },
    head, facts,
    h('div', { class: 'grid-2 result-details' },
      h('div', {}, h('h3', {}, matched ? 'Alternatives' : 'Ranked places'), alternatives),
      h('div', {}, h('h3', {}, 'Timing'), timing)),
    matched ? h('div', {}, h('h3', {}, 'Annotations'), h('div', { id: 'query-annotations' }, loading('Loading…'))) : null);
}

// The matched template (frame 0 of place.template.scene) with the regions of the annotations
// drawn on it; annotations of other scenes or frames are listed as text below.
async function templateFigure(answer, slot) {
  if (answer.status !== 'match' || !answer.place) {
    return [h('div', { id: 'query-template', class: 'frame' }, placeholder('none', 'no template: nothing matched')),
      h('figcaption', { class: 'muted' }, 'Matched template')];
  }
  const place = answer.place;
  const sceneId = place.template.scene;
  let scene = sceneId;
  try {
    scene = await api(`/v1/places/${place.id}/scenes/${sceneId}`, { signal: routeSignal() });
  } catch (err) {
    if (isAbort(err)) throw err;
  }
  const onTemplate = (a) => a.region && (a.region.scene === sceneId || a.region.scene == null) && (a.region.frame ?? 0) === 0;
  const drawn = answer.annotations.filter(onTemplate);
  const boxes = drawn.map((a, i) => ({ region: a.region, label: `${i + 1}. ${a.text}` }));
  const picture = framePicture({ placeId: place.id, scene, boxes, alt: `Template scene #${sceneId}`, cls: 'template-frame' });
  picture.id = 'query-template';
  picture.dataset.sceneId = sceneId;
  if (slot) {
    slot.replaceChildren(answer.annotations.length
      ? h('ul', { class: 'query-annotation-list' }, answer.annotations.map((a) => {
        const k = drawn.indexOf(a);
        return h('li', { class: 'annotation', dataset: { annotationId: a.id } },
          h('strong', {}, k >= 0 ? `${k + 1}. ${a.text}` : a.text),
          h('span', { class: 'muted small' }, k >= 0 ? ' · drawn on the template' : a.region ? ` · ${describeRegion(a.region)}` : ' · no region'),
          Object.keys(a.payload ?? {}).length ? h('pre', { class: 'annotation-payload' }, JSON.stringify(a.payload, null, 2)) : null);
      }))
      : h('p', { class: 'muted' }, 'The place has no annotations.'));
  }
  const condition = place.template.condition || (typeof scene === 'object' ? scene.condition : null);
  return [picture, h('figcaption', { class: 'muted' }, `Matched template · scene #${sceneId}${condition ? ` · ${condition}` : ''}`)];
}

/* ---------- jobs ---------- */

async function renderJobs(view) {
  setTitle('Jobs');
  const live = h('span', { id: 'jobs-live', class: 'live', dataset: { state: 'closed' } }, 'reconnecting…');
  const list = h('ul', { id: 'jobs-list', class: 'job-list', 'aria-label': 'Jobs', 'aria-busy': 'true' }, h('li', { class: 'list-note' }, loading('Loading jobs…')));
  const retrainAll = h('button', { id: 'retrain-all', type: 'button', class: 'btn btn-primary' }, 'Retrain every place');
  const ids = h('input', { id: 'retrain-places', type: 'text', placeholder: 'e.g. 1, 4, 7', inputmode: 'numeric', autocomplete: 'off' });
  const retrainSome = h('button', { id: 'retrain-some', type: 'button', class: 'btn' }, 'Retrain these');
  view.append(h('div', { class: 'page' },
    pageHeader('Jobs', 'Background training: retrains, and the debounced jobs that train places with new scenes.', live),
    card('Retrain', h('div', { class: 'toolbar' }, retrainAll,
      h('div', { class: 'field field-grow' }, h('label', { for: 'retrain-places' }, 'Place ids (comma-separated)'), ids), retrainSome)),
    h('section', { class: 'card card-flush' }, list)));

  const jobs = new Map();
  const upsert = (job) => {
    jobs.set(job.id, job);
    const row = jobRow(job);
    const old = list.querySelector(`.job-row[data-job-id="${job.id}"]`);
    const hadFocus = old?.contains(document.activeElement);
    if (old) old.replaceWith(row);
    else {
      list.querySelector('.list-note')?.remove();
      const after = [...list.children].find((li) => Number(li.dataset.jobId) < job.id);
      list.insertBefore(row, after || null);
    }
    if (hadFocus) (row.querySelector('.job-cancel') || row).focus();
  };
  const cancel = async (job) => {
    upsert(await api(`/v1/admin/jobs/${job.id}/cancel`, { method: 'POST', signal: routeSignal() }));
    showMessage(`Cancel requested for job #${job.id}.`);
  };
  list.addEventListener('click', (e) => {
    const button = e.target.closest('.job-cancel');
    if (!button) return;
    button.disabled = true;
    cancel(jobs.get(Number(button.dataset.jobId))).catch((err) => { button.disabled = false; reportError(err); });
  });
  const retrain = async (body) => {
    const job = await api('/v1/admin/retrain', { method: 'POST', json: body, signal: routeSignal() });
    upsert(job);
    showMessage(`Retrain job #${job.id} queued for ${body.places ? plural(body.places.length, 'place') : 'every place'}.`);
  };
  retrainAll.addEventListener('click', () => retrain({}).catch(reportError));
  retrainSome.addEventListener('click', () => {
    const places = parseIds(ids.value);
    if (!places) { showError('Place ids must be whole numbers separated by commas, e.g. 1, 4, 7.'); ids.focus(); return; }
    retrain({ places }).catch(reportError);
  });
  ids.addEventListener('keydown', (e) => { if (e.key === 'Enter') retrainSome.click(); });

  const refresh = async () => {
    const page = await api('/v1/admin/jobs?limit=50', { signal: routeSignal() });
    list.removeAttribute('aria-busy');
    page.items.forEach(upsert);
    if (!jobs.size) list.replaceChildren(h('li', { class: 'list-note' }, emptyState('jobs-empty', 'No jobs yet.', 'Uploads queue training jobs; “Retrain every place” queues one now.')));
  };
  await refresh();
  followJobs(upsert, refresh, (open) => {
    live.textContent = open ? 'live' : 'reconnecting…';
    live.dataset.state = open ? 'open' : 'closed';
  }).catch(reportError);
}

function parseIds(text) {
  const parts = text.split(/[\s,]+/).filter(Boolean);
  if (!parts.length || !parts.every((p) => /^\d+$/.test(p))) return null;
  return [...new Set(parts.map(Number))];
}

function jobRow(job) {
  const p = job.progress || { done: 0, total: 0 };
  const active = job.state === 'queued' || job.state === 'running';
  const bar = h('progress', { class: 'job-progress', max: Math.max(1, p.total), value: p.done, 'aria-label': `Job ${job.id}: ${p.done} of ${p.total} places` });
  const times = [`created ${fmtTime(job.created_at_ms)}`];
  if (job.started_at_ms) times.push(`started ${fmtTime(job.started_at_ms)}`);
  if (job.finished_at_ms) times.push(`finished ${fmtTime(job.finished_at_ms)}`);
  if (job.duration_ms != null) times.push(fmtDuration(job.duration_ms));
  const details = [];
  if (job.error) details.push(h('p', { class: 'job-error' }, job.error));
  for (const f of job.failures || []) details.push(h('p', { class: 'job-error' }, `place #${f.place}: ${f.error}`));
  const rr = job.rerank;
  return h('li', { class: 'job-row', dataset: { jobId: job.id, state: job.state }, tabindex: '-1' },
    h('div', { class: 'job-id' }, h('strong', {}, `#${job.id}`), h('span', { class: 'muted small' }, job.kind)),
    h('div', { class: 'job-main' },
      h('div', {}, h('span', { class: `badge state state-${job.state}` }, job.state),
        job.cancel_requested && active ? h('span', { class: 'muted small' }, ' cancel requested') : null,
        job.resumed ? h('span', { class: 'muted small' }, ` · resumed ${plural(job.resumed, 'time')}`) : null,
        h('span', { class: 'muted small' }, ` · ${job.places?.length ? plural(job.places.length, 'place') : 'every dirty or listed place'}`),
        job.lambda != null ? h('span', { class: 'muted small' }, ` · λ ${num(job.lambda, 4)}`) : null),
      h('p', { class: 'muted small job-times' }, times.join(' · ')),
      details),
    h('div', { class: 'job-progress-cell' }, bar, h('span', { class: 'small muted' }, `${p.done} / ${p.total} places`),
      rr ? h('span', { class: 'small muted job-rerank' }, `re-rank ${rr.mode}: ${rr.done} / ${rr.total}${rr.without_model ? ` (${rr.without_model} without model)` : ''}`) : null),
    h('div', { class: 'job-actions' }, active
      ? h('button', { type: 'button', class: 'btn btn-small job-cancel', dataset: { jobId: job.id }, disabled: job.cancel_requested, 'aria-label': `Cancel job ${job.id}` },
        job.cancel_requested ? 'Cancelling…' : 'Cancel')
      : null));
}

// The job event stream, read with fetch (EventSource cannot send the key). Reconnects with a
// backoff of 1, 2, 4, 8, 10, 10 ... s, refreshing the list after each reconnect (events sent
// while away are lost); stops when the route is left (its signal aborts).
async function followJobs(onJob, refresh, setLive) {
  const signal = routeSignal();
  let delay = 1000;
  let reconnecting = false;
  while (!signal.aborted) {
    try {
      const response = await api('/v1/admin/jobs/events', { raw: true, signal, headers: { Accept: 'text/event-stream' } });
      setLive(true);
      delay = 1000;
      if (reconnecting) refresh().catch(reportError);
      await readEvents(response.body, (event) => {
        if (event.type !== 'job') return;
        try { onJob(JSON.parse(event.data)); } catch { /* a malformed event is skipped */ }
      });
    } catch (err) {
      if (signal.aborted || isAbort(err)) return;
      if (err instanceof ApiError && (err.status === 401 || err.status === 403)) { setLive(false); reportError(err); return; }
    }
    if (signal.aborted) return;
    setLive(false);
    reconnecting = true;
    await sleep(delay, signal);
    delay = Math.min(delay * 2, 10000);
  }
}

// A minimal text/event-stream parser: fields `event` and `data`, `:` comments, blank line ends
// an event; lines may end in \n, \r\n or \r.
async function readEvents(body, onEvent) {
  const reader = body.getReader();
  const decoder = new TextDecoder();
  let buffer = '';
  let type = 'message';
  let data = [];
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buffer += decoder.decode(value, { stream: true });
    const lines = buffer.split(/\r\n|\r|\n/);
    buffer = lines.pop();
    for (const line of lines) {
      if (line === '') {
        if (data.length) onEvent({ type, data: data.join('\n') });
        type = 'message';
        data = [];
      } else if (!line.startsWith(':')) {
        const colon = line.indexOf(':');
        const name = colon < 0 ? line : line.slice(0, colon);
        const val = colon < 0 ? '' : line.slice(colon + 1).replace(/^ /, '');
        if (name === 'event') type = val;
        else if (name === 'data') data.push(val);
      }
    }
  }
}

/* ---------- settings ---------- */

// Each runtime setting the console edits: how to show it and how to read it back.
const SETTINGS = [
  { key: 'gamma', id: 'setting-gamma', label: 'Gamma (γ): coverage of total representativeness', kind: 'range', min: 0.05, max: 1, step: 0.01,
    hint: 'Smaller keeps fewer templates per place. Applies at once: templates are re-selected from the stored ρ, with no new solve.' },
  { key: 'lambda', id: 'setting-lambda', label: 'Lambda (λ): LORS sparsity', kind: 'number', min: 0, step: 'any',
    hint: 'Used by the next trainings (retrain to apply it now).' },
  { key: 'threshold', id: 'setting-threshold', label: 'Threshold (cosine)', kind: 'number', min: -1, max: 1, step: 0.01,
    hint: 'Minimum cosine of an accepted place (threshold acceptance, and maps without calibration).' },
  { key: 'margin', id: 'setting-margin', label: 'Margin', kind: 'number', min: 0, max: 2, step: 0.005,
    hint: 'Minimum lead of the best place over the runner-up.' },
  { key: 'acceptance', id: 'setting-acceptance', label: 'Acceptance', kind: 'select', options: ['calibrated', 'threshold'],
    hint: 'Calibrated: accept when the learned confidence reaches the target precision. Threshold: by threshold and margin only.' },
  { key: 'target_precision', id: 'setting-target-precision', label: 'Target precision', kind: 'number', min: 0.01, max: 1, step: 0.01,
    hint: 'Precision the calibrated acceptance aims for, in (0, 1].' },
  { key: 'rerank', id: 'setting-rerank', label: 'Second stage (re-rank)', kind: 'select', options: ['none', 'halge', 'hierarchical'],
    hint: 'A mode other than none queues a retrain of every place to fit its models.' },
  { key: 'rerank_shortlist', id: 'setting-rerank-shortlist', label: 'Re-rank shortlist', kind: 'number', min: 1, max: 50, step: 1,
    hint: 'Places the second stage re-scores, 1 to 50.' },
];

const roundSetting = (v) => (typeof v === 'number' ? Number(v.toPrecision(6)) : v);

async function renderSettings(view) {
  setTitle('Settings');
  const page = h('div', { class: 'page' }, pageHeader('Settings', 'Runtime settings of matching and template selection; saved ones apply at once.'), loading('Loading settings…'));
  view.append(page);
  const [settings, calibration] = await Promise.all([
    api('/v1/admin/settings', { signal: routeSignal() }),
    api('/v1/admin/calibration', { signal: routeSignal() }).catch((err) => { if (isAbort(err)) throw err; reportError(err); return null; }),
  ]);
  const saved = {};
  const controls = {};
  const fields = [];
  for (const spec of SETTINGS) {
    if (!(spec.key in settings)) continue; // show only what this server has
    saved[spec.key] = roundSetting(settings[spec.key]);
    controls[spec.key] = settingControl(spec, saved[spec.key]);
    fields.push(controls[spec.key].field);
  }
  const save = h('button', { id: 'settings-save', type: 'submit', class: 'btn btn-primary' }, 'Save changes');
  const form = h('form', { id: 'settings-form', class: 'form settings-form', novalidate: true }, fields, h('div', { class: 'form-actions' }, save));
  const preview = h('p', { id: 'gamma-preview', class: 'preview-text', 'aria-live': 'polite' }, 'Loading the gamma preview…');
  const gammaSlot = h('div', { class: 'chart-slot' });
  const prSlot = h('div', { class: 'chart-slot' });
  const recallSlot = h('div', { class: 'chart-slot' }, loading('Evaluating the map at smaller gammas…'));
  page.replaceChildren(page.firstChild,
    h('div', { class: 'grid-2 settings-grid' },
      card('Runtime settings', form),
      h('div', { class: 'stack' },
        card('Gamma preview', preview, gammaSlot),
        card('What a smaller gamma costs in recognition', recallSlot),
        card('Precision and recall of the calibration', prSlot))));

  const drawPr = (curves) => prSlot.replaceChildren(prChart(curves, Number(controls.target_precision?.read() ?? saved.target_precision)));
  drawPr(calibration?.curves || []);
  // The self-evaluation scans the map once per gamma, so it is asked for once per visit and save.
  const drawRecall = () => api('/v1/admin/gamma-evaluation', { signal: routeSignal() })
    .then((data) => recallSlot.replaceChildren(gammaRecallChart(data)))
    .catch((err) => { if (!isAbort(err)) { recallSlot.replaceChildren(); reportError(err); } });
  drawRecall();

  let seq = 0;
  const updatePreview = async () => {
    const mine = ++seq;
    const gamma = Number(controls.gamma.read());
    const data = await api(`/v1/admin/gamma-preview?gamma=${gamma.toFixed(2)}`, { signal: routeSignal() });
    if (mine !== seq) return;
    preview.textContent = `At gamma ${data.gamma.toFixed(2)} the map would keep ${data.templates_kept} of ${data.scenes} scenes as templates `
      + `(now ${data.templates_kept_now} at ${data.gamma_now.toFixed(2)})`;
    preview.dataset.templatesKept = data.templates_kept;
    gammaSlot.replaceChildren(gammaChart(data));
  };
  const onGamma = debounce(() => updatePreview().catch(reportError), 150);
  scope.cleanups.push(onGamma.cancel);
  controls.gamma?.input.addEventListener('input', onGamma);
  controls.target_precision?.input.addEventListener('change', () => drawPr(calibration?.curves || []));
  if (controls.gamma) updatePreview().catch(reportError);
  else preview.textContent = 'This server has no gamma setting.';

  form.addEventListener('submit', (e) => {
    e.preventDefault();
    const change = {};
    for (const [key, control] of Object.entries(controls)) {
      const value = control.read();
      if (typeof value === 'number' && !Number.isFinite(value)) { showError(`${control.spec.label} must be a number.`); control.input.focus(); return; }
      if (value !== saved[key]) change[key] = value;
    }
    if (!Object.keys(change).length) { showMessage('Nothing changed.'); return; }
    save.disabled = true;
    api('/v1/admin/settings', { method: 'PUT', json: change, signal: routeSignal() })
      .then(async (answer) => {
        for (const [key, control] of Object.entries(controls)) {
          if (key in answer.settings) { saved[key] = roundSetting(answer.settings[key]); control.write(saved[key]); }
        }
        showMessage(savedMessage(change, answer));
        const fresh = await api('/v1/admin/calibration', { signal: routeSignal() });
        if (calibration) calibration.curves = fresh.curves;
        drawPr(fresh.curves);
        drawRecall();
        if (controls.gamma) await updatePreview();
      })
      .catch(reportError)
      .finally(() => { save.disabled = false; });
  });
}

function settingControl(spec, value) {
  let input;
  let output = null;
  if (spec.kind === 'select') {
    input = h('select', { id: spec.id, value }, spec.options.map((o) => h('option', { value: o }, o)));
  } else {
    input = h('input', { id: spec.id, type: spec.kind, min: spec.min, max: spec.max, step: spec.step, value, inputmode: 'decimal' });
  }
  if (spec.kind === 'range') {
    output = h('output', { id: `${spec.id}-value`, for: spec.id, class: 'range-value' }, Number(value).toFixed(2));
    input.addEventListener('input', () => { output.textContent = Number(input.value).toFixed(2); });
  }
  const wrap = field(spec.id, spec.label, input, spec.hint);
  if (output) wrap.querySelector('label').after(h('div', { class: 'range-row' }, input, output));
  const read = () => {
    if (spec.kind === 'select') return input.value;
    return input.value.trim() === '' ? NaN : roundSetting(Number(input.value));
  };
  const write = (v) => {
    input.value = String(v);
    if (output) output.textContent = Number(v).toFixed(2);
  };
  return { spec, input, field: wrap, read, write };
}

function savedMessage(change, answer) {
  const parts = [`Saved ${Object.keys(change).join(', ')}.`];
  if ('gamma' in change) parts.push(`${plural(answer.reselected_places, 'place')} re-selected ${answer.reselected_places === 1 ? 'its' : 'their'} templates.`);
  if (answer.retrain_needed) parts.push('Retrain (Jobs page) to apply the change to every model now.');
  if (answer.rerank_job != null) parts.push(`Retrain job #${answer.rerank_job} queued to fit the re-rank models.`);
  if (answer.verify_job != null && answer.verify_job !== answer.rerank_job) parts.push(`Retrain job #${answer.verify_job} queued to extract local features for verification.`);
  return parts.join(' ');
}

// Templates kept against gamma, with markers at the previewed gamma and the one in use.
function gammaChart(data) {
  const curve = [...data.curve].sort((a, b) => a.gamma - b.gamma);
  const top = Math.max(data.scenes, ...curve.map((p) => p.templates_kept), 1);
  const yt = ticks(0, top, 4);
  const c = chart({
    id: 'gamma-curve', cls: 'gamma-chart', label: 'Templates kept as a function of gamma', height: 240,
    x: { domain: [0, 1], ticks: [0, 0.2, 0.4, 0.6, 0.8, 1], format: (t) => t.toFixed(1), label: 'gamma' },
    y: { domain: [0, yt[yt.length - 1]], ticks: yt, format: (t) => String(t), label: 'templates kept' },
  });
  if (data.scenes) {
    c.svg.append(s('line', { class: 'ref-line', x1: c.m.l, x2: c.m.l + c.pw, y1: c.sy(data.scenes), y2: c.sy(data.scenes) }),
      s('text', { class: 'ref-label', x: c.m.l + 6, y: c.sy(data.scenes) - 5, text: `all ${data.scenes} scenes` }));
  }
  c.svg.append(s('polyline', { class: 'curve', points: curve.map((p) => `${c.sx(p.gamma)},${c.sy(p.templates_kept)}`).join(' ') }));
  const marker = (cls, gamma, kept, text, dy) => s('g', { class: cls },
    s('line', { class: 'marker-line', x1: c.sx(gamma), x2: c.sx(gamma), y1: c.m.t, y2: c.m.t + c.ph }),
    s('circle', { cx: c.sx(gamma), cy: c.sy(kept), r: 5 }),
    s('text', { x: c.sx(gamma) + (gamma > 0.75 ? -8 : 8), y: c.m.t + dy, 'text-anchor': gamma > 0.75 ? 'end' : 'start', text }),
    s('title', { text }));
  c.svg.append(marker('gamma-marker gamma-marker-now', data.gamma_now, data.templates_kept_now, `now ${data.gamma_now.toFixed(2)}: ${data.templates_kept_now}`, 28));
  c.svg.append(marker('gamma-marker gamma-marker-preview', data.gamma, data.templates_kept, `${data.gamma.toFixed(2)}: ${data.templates_kept}`, 12));
  return h('div', { class: 'chart-wrap' }, c.svg,
    legend([['swatch-curve', 'templates kept'], ['swatch-preview', 'slider'], ['swatch-now', 'in use']]),
    h('p', { class: 'caption' }, `Over ${plural(data.places, 'trained place')} and ${plural(data.scenes, 'solved scene')}.`));
}

// Leave-one-out R@1 against gamma, up to the gamma in use (the map's own self-evaluation).
function gammaRecallChart(data) {
  const points = [...data.points].sort((a, b) => a.gamma - b.gamma);
  if (!points.length || !points[0].samples) {
    return h('p', { id: 'gamma-recall-curve', class: 'chart-empty' }, 'The map has no templates to evaluate yet (train it first)');
  }
  const c = chart({
    id: 'gamma-recall-curve', cls: 'gamma-recall-chart', label: 'Leave-one-out recall at 1 as a function of gamma', height: 220,
    x: { domain: [0, 1], ticks: [0, 0.2, 0.4, 0.6, 0.8, 1], format: (t) => t.toFixed(1), label: 'gamma' },
    y: { domain: [0, 1], ticks: [0, 0.25, 0.5, 0.75, 1], format: (t) => t.toFixed(2), label: 'R@1' },
  });
  c.svg.append(s('polyline', { class: 'curve', points: points.map((p) => `${c.sx(p.gamma)},${c.sy(p.recall_at_1)}`).join(' ') }));
  for (const p of points) {
    c.svg.append(s('circle', { class: 'recall-point', cx: c.sx(p.gamma), cy: c.sy(p.recall_at_1), r: 3.5 },
      s('title', { text: `gamma ${p.gamma.toFixed(2)}: R@1 ${num(p.recall_at_1, 3)} (${p.correct} of ${p.samples}) with ${plural(p.templates_kept, 'template')}` })));
  }
  const last = points[points.length - 1];
  return h('div', { class: 'chart-wrap' }, c.svg,
    h('p', { class: 'caption' }, `Each of ${plural(last.samples, 'template')} is queried as one frame with its condition held out, `
      + `answered only by the templates each gamma keeps; at ${last.gamma.toFixed(2)} (in use) R@1 is ${num(last.recall_at_1, 3)}. `
      + 'Larger gammas are not shown: their extra templates are not in the live index.'));
}

// Precision against recall of each calibration (one line per query length).
function prChart(curves, target) {
  if (!curves.length) return h('p', { id: 'pr-curve', class: 'chart-empty' }, 'The map has no calibration yet (train it first)');
  const all = curves.flatMap((c) => c.points);
  const low = Math.min(...all.map((p) => p.precision), Number.isFinite(target) ? target : 1);
  const yLo = Math.min(0.9, Math.max(0, Math.floor(low * 10) / 10));
  const yt = ticks(yLo, 1, 5);
  const c = chart({
    id: 'pr-curve', cls: 'pr-chart', label: 'Precision against recall of the map’s calibration', height: 260,
    x: { domain: [0, 1], ticks: [0, 0.2, 0.4, 0.6, 0.8, 1], format: (t) => t.toFixed(1), label: 'recall' },
    y: { domain: [yLo, 1], ticks: yt, format: (t) => t.toFixed(2), label: 'precision' },
  });
  if (Number.isFinite(target) && target >= yLo) {
    c.svg.append(s('line', { class: 'pr-target', x1: c.m.l, x2: c.m.l + c.pw, y1: c.sy(target), y2: c.sy(target) }),
      s('text', { class: 'ref-label', x: c.m.l + c.pw - 4, y: c.sy(target) - 5, 'text-anchor': 'end', text: `target ${target.toFixed(2)}` }));
  }
  curves.forEach((curve, i) => {
    const points = [...curve.points].sort((a, b) => a.recall - b.recall);
    const g = s('g', { class: `series series-${i % 4}`, 'data-frames': curve.frames });
    g.append(s('polyline', { class: 'curve', points: points.map((p) => `${c.sx(p.recall)},${c.sy(p.precision)}`).join(' ') }));
    for (const p of points.length <= 60 ? points : []) {
      g.append(s('circle', { cx: c.sx(p.recall), cy: c.sy(p.precision), r: 2.5 },
        s('title', { text: `min confidence ${num(p.min_confidence, 3)}: precision ${num(p.precision, 3)}, recall ${num(p.recall, 3)}` })));
    }
    c.svg.append(g);
  });
  return h('div', { class: 'chart-wrap' }, c.svg,
    legend(curves.map((curve, i) => [`swatch-series-${i % 4}`,
      `${plural(curve.frames, 'frame')} per query: ${curve.samples} samples, ${pct(curve.samples ? curve.correct / curve.samples : 0)} answered right`]).concat([['swatch-target', 'target precision']])),
    h('p', { class: 'caption' }, 'Leave-one-out queries at the last training: each point accepts answers of at least some confidence; '
      + 'precision among those accepted, recall over all samples.'));
}

/* ---------- keys ---------- */

async function renderKeys(view) {
  setTitle('Keys');
  const role = h('select', { id: 'key-role', value: 'query' }, ['query', 'robot', 'admin'].map((r) => h('option', { value: r }, r)));
  const label = h('input', { id: 'key-label', type: 'text', maxlength: '4096', placeholder: 'e.g. robot-7 or AR app', autocomplete: 'off' });
  const create = h('button', { id: 'key-create', type: 'submit', class: 'btn btn-primary' }, 'Create key');
  const created = h('div', { id: 'key-created', class: 'key-created', hidden: true });
  const list = h('ul', { id: 'keys-list', class: 'key-list', 'aria-label': 'API keys' }, h('li', { class: 'list-note' }, loading('Loading keys…')));
  const form = h('form', { class: 'toolbar', id: 'key-form', novalidate: true },
    field('key-role', 'Role', role), h('div', { class: 'field field-grow' }, h('label', { for: 'key-label' }, 'Label (optional)'), label), create);
  view.append(h('div', { class: 'page' },
    pageHeader('API keys', 'Roles: query (read and query) < robot (upload, annotate) < admin (everything under /v1/admin).'),
    card('New key', form, created),
    h('section', { class: 'card card-flush' }, list)));

  const reload = async () => {
    const keys = await api('/v1/admin/keys', { signal: routeSignal() });
    keys.sort((a, b) => b.id - a.id);
    list.replaceChildren(...keys.map((k) => keyRow(k, revoke)));
    if (!keys.length) list.append(h('li', { class: 'list-note' }, emptyState('keys-empty', 'No keys.', null)));
  };
  const revoke = async (key) => {
    await api(`/v1/admin/keys/${key.id}`, { method: 'DELETE', signal: routeSignal() });
    showMessage(`Key #${key.id} revoked.`);
    await reload();
  };
  form.addEventListener('submit', (e) => {
    e.preventDefault();
    const body = { role: role.value };
    if (label.value.trim()) body.label = label.value.trim();
    create.disabled = true;
    api('/v1/admin/keys', { method: 'POST', json: body, signal: routeSignal() })
      .then(async (key) => {
        showCreatedKey(created, key);
        label.value = '';
        await reload();
      })
      .catch(reportError)
      .finally(() => { create.disabled = false; });
  });
  await reload();
}

function showCreatedKey(container, key) {
  const value = h('input', { id: 'key-created-value', type: 'text', readonly: true, value: key.key || '', spellcheck: 'false', 'aria-label': 'The new key' });
  const copy = h('button', { id: 'key-copy', type: 'button', class: 'btn' }, 'Copy');
  copy.addEventListener('click', async () => {
    try {
      await navigator.clipboard.writeText(value.value);
      showMessage('Key copied to the clipboard.');
    } catch {
      // No clipboard (e.g. plain http): select it so Ctrl+C / Cmd+C copies it.
      value.focus();
      value.select();
      showMessage('Key selected: press Ctrl+C (Cmd+C) to copy it.');
    }
  });
  container.replaceChildren(
    h('p', {}, h('strong', {}, `Key #${key.id} (${key.role}) created.`), ' Copy it now: the server keeps only its hash and will not show it again.'),
    h('div', { class: 'copy-row' }, value, copy));
  container.hidden = false;
  value.focus();
  value.select();
}

function keyRow(key, revoke) {
  const own = key.id === session.keyId;
  const actions = h('div', { class: 'row-actions' });
  const idle = () => {
    if (key.revoked) { actions.replaceChildren(); return; }
    const button = h('button', { type: 'button', class: 'btn btn-small btn-danger-quiet key-revoke', 'aria-label': `Revoke key ${key.id}` }, 'Revoke');
    button.addEventListener('click', confirming);
    actions.replaceChildren(button);
  };
  const confirming = () => {
    const yes = h('button', { type: 'button', class: 'btn btn-small btn-danger key-revoke-confirm' }, 'Yes, revoke');
    const no = h('button', { type: 'button', class: 'btn btn-small key-revoke-cancel' }, 'No');
    yes.addEventListener('click', () => { yes.disabled = true; revoke(key).catch((err) => { reportError(err); idle(); }); });
    no.addEventListener('click', idle);
    actions.replaceChildren(h('span', { class: 'confirm-text' }, own ? 'This is your key: you will be signed out. Revoke?' : 'Really revoke?'), yes, no);
    no.focus();
  };
  idle();
  return h('li', { class: `key-row${key.revoked ? ' is-revoked' : ''}`, dataset: { keyId: key.id, revoked: String(key.revoked) } },
    h('div', { class: 'key-id' }, h('strong', {}, `#${key.id}`), own ? h('span', { class: 'badge badge-info' }, 'this key') : null),
    h('div', { class: 'key-main' }, h('span', { class: 'key-label' }, key.label || h('span', { class: 'muted' }, 'no label')),
      h('span', { class: 'muted small' }, `created ${fmtTime(key.created_at_ms)}`)),
    h('span', { class: 'role-badge', dataset: { role: key.role } }, key.role),
    h('span', { class: `badge ${key.revoked ? 'badge-danger' : 'badge-ok'} key-state` }, key.revoked ? 'revoked' : 'active'),
    actions);
}

/* ---------- navigation and routing ---------- */

const ICONS = {
  places: 'M12 2a7 7 0 0 0-7 7c0 5.2 7 13 7 13s7-7.8 7-13a7 7 0 0 0-7-7zm0 9.5A2.5 2.5 0 1 1 12 6.5a2.5 2.5 0 0 1 0 5z',
  query: 'M4 7h3l2-3h6l2 3h3a1 1 0 0 1 1 1v11a1 1 0 0 1-1 1H4a1 1 0 0 1-1-1V8a1 1 0 0 1 1-1zm8 3.5a3.5 3.5 0 1 0 0 7 3.5 3.5 0 0 0 0-7z',
  jobs: 'M4 5h16v2H4zm0 6h10v2H4zm0 6h16v2H4zM17 10l4 2-4 2z',
  settings: 'M4 6h9v2H4zm12 0h4v2h-4zm-3-2h2v6h-2zM4 16h4v2H4zm7 0h9v2h-9zm-3-2h2v6H8z',
  keys: 'M14.5 3a6.5 6.5 0 0 0-6.2 8.5L2 17.8V22h4.2v-2.2h2.2v-2.2h2.2l1.3-1.3A6.5 6.5 0 1 0 14.5 3zm2 6a1.5 1.5 0 1 1 0-3 1.5 1.5 0 0 1 0 3z',
};

const NAV = [
  { name: 'places', label: 'Places', role: 'query' },
  { name: 'query', label: 'Query', role: 'query' },
  { name: 'jobs', label: 'Jobs', role: 'admin' },
  { name: 'settings', label: 'Settings', role: 'admin' },
  { name: 'keys', label: 'Keys', role: 'admin' },
];

const ROUTES = [
  { pattern: /^#\/places\/?$/, nav: 'places', role: 'query', render: renderPlaces },
  { pattern: /^#\/places\/(\d+)$/, nav: 'places', role: 'query', render: renderPlace },
  { pattern: /^#\/query$/, nav: 'query', role: 'query', render: renderQuery },
  { pattern: /^#\/jobs$/, nav: 'jobs', role: 'admin', render: renderJobs },
  { pattern: /^#\/settings$/, nav: 'settings', role: 'admin', render: renderSettings },
  { pattern: /^#\/keys$/, nav: 'keys', role: 'admin', render: renderKeys },
];

function buildNav() {
  // Entries the role may not use are not rendered at all.
  $('#nav-list').replaceChildren(...NAV.filter((item) => hasRole(item.role)).map((item) =>
    h('li', {}, h('a', { id: `nav-${item.name}`, href: `#/${item.name}`, class: 'nav-link' },
      s('svg', { class: 'nav-icon', viewBox: '0 0 24 24', 'aria-hidden': 'true' }, s('path', { d: ICONS[item.name] })),
      h('span', {}, item.label)))));
  $('#nav').hidden = false;
}

function endScope() {
  if (!scope) return;
  scope.controller.abort();
  for (const fn of scope.cleanups) {
    try { fn(); } catch { /* cleanup must not stop the next page */ }
  }
  scope = null;
}

function route(moveFocus) {
  if (!session.role) return;
  const hash = location.hash;
  if (hash === '' || hash === '#' || hash === '#/') history.replaceState(null, '', '#/places');
  else if (!hash.startsWith('#/')) return; // an in-page anchor (the skip link), not a route
  endScope();
  const controller = new AbortController();
  scope = { controller, signal: controller.signal, cleanups: [] };
  clearMessages();
  const view = $('#view');
  view.replaceChildren();
  let match = null;
  const entry = ROUTES.find((r) => (match = r.pattern.exec(location.hash)));
  for (const link of document.querySelectorAll('.nav-link')) {
    if (entry && link.id === `nav-${entry.nav}`) link.setAttribute('aria-current', 'page');
    else link.removeAttribute('aria-current');
  }
  if (!entry) {
    setTitle('Not found');
    view.append(h('div', { class: 'page' }, pageHeader('Page not found', `Nothing lives at ${location.hash}.`), h('p', {}, h('a', { href: '#/places' }, 'Go to the places'))));
    return;
  }
  if (!hasRole(entry.role)) {
    setTitle('Not allowed');
    view.append(h('div', { class: 'page' }, pageHeader('Not allowed', `This page needs the ${entry.role} role; this key has the ${session.role} role.`)));
    return;
  }
  const mine = scope;
  entry.render(view, ...match.slice(1)).catch((err) => {
    if (scope !== mine) return;
    reportError(err);
    // Replace a page stuck on "Loading…" with a short note; the alert says why.
    for (const note of view.querySelectorAll('.loading-note')) note.replaceWith(h('p', { class: 'muted load-failed' }, 'This could not be loaded.'));
  });
  if (moveFocus) requestAnimationFrame(() => view.querySelector('.page-title')?.focus({ preventScroll: true }));
}

function boot() {
  $('#signin-form').addEventListener('submit', (e) => {
    e.preventDefault();
    const key = $('#signin-key').value.trim();
    if (!key) { $('#signin-message').textContent = 'Enter an API key.'; return; }
    $('#signin-message').textContent = '';
    startSession(key, false).catch(reportError);
  });
  $('#signout').addEventListener('click', () => {
    endSession();
    showSignin('Signed out. The key was removed from this tab.');
  });
  $('#error-dismiss').addEventListener('click', clearError);
  $('#skip-link').addEventListener('click', (e) => { e.preventDefault(); $('#main').focus(); });
  window.addEventListener('hashchange', () => route(true));
  // Last resort: anything that escaped a catch is shown, not left in the console.
  window.addEventListener('unhandledrejection', (e) => { e.preventDefault(); reportError(e.reason); });
  window.addEventListener('error', (e) => { if (e.error) reportError(e.error); });
  const key = sessionStorage.getItem(KEY_STORAGE);
  if (key) startSession(key, true).catch(reportError);
  else showSignin('');
}

boot();
