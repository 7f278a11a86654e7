// The ftc dashboard: plain JavaScript, no library, no build step.
// Reads: the /v1 routes with the key as X-API-Key (the key is kept in sessionStorage, for this tab only).
// Live: one WebSocket (/v1/dashboard/live), opened with a single-use ticket that POST /v1/dashboard/tickets
// gives for the key; the server pushes at most 10 frames a second.
'use strict';

const KEY_STORE = 'ftc-api-key';
const TANK_COLOURS = ['#1f77b4', '#ff7f0e', '#2ca02c', '#d62728', '#9467bd', '#8c564b'];
const MODE_COLOURS = {
  nominal: '#2f8f46', buffering: '#c48a00', identifying: '#8a5cc4', ranking: '#1f6fc4', adapting: '#c4421f',
};
const MAX_POINTS = 2048;

const state = {
  key: sessionStorage.getItem(KEY_STORE),
  ws: null,
  subscription: null,
  reconnect: null,
  timers: [],
  plant: null, // the plant view's data: samples, marks, episodes, live
  onFleet: null,
  onPlant: null,
};

// ------------------------------------------------------------------------------------------ helpers
const $ = (selector, root = document) => root.querySelector(selector);

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs)) {
    if (name === 'class') node.className = value;
    else if (name === 'text') node.textContent = value;
    else if (name.startsWith('on')) node.addEventListener(name.slice(2), value);
    else if (value !== null && value !== undefined) node.setAttribute(name, value);
  }
  for (const child of children) {
    if (child === null || child === undefined) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

function svg(tag, attrs = {}) {
  const node = document.createElementNS('http://www.w3.org/2000/svg', tag);
  for (const [name, value] of Object.entries(attrs)) node.setAttribute(name, value);
  return node;
}

function fmt(value, digits = 3) {
  if (value === null || value === undefined || Number.isNaN(value)) return '–';
  return Number(value).toFixed(digits);
}

function modeBadge(mode) {
  return el('span', { class: `mode mode-${mode}`, text: mode });
}

function progressBar(fraction) {
  const inner = el('span');
  inner.style.width = `${Math.max(0, Math.min(1, fraction)) * 100}%`;
  return el('span', { class: 'bar' }, inner);
}

function policyLink(id) {
  if (id === null || id === undefined) return el('span', { class: 'muted', text: 'none' });
  return el('a', { href: `#/library/${id}`, text: `#${id}` });
}

// Whether what a node shows must change (links stay clickable while the data stay the same).
function changed(node, key) {
  const text = JSON.stringify(key);
  if (node.dataset.shown === text) return false;
  node.dataset.shown = text;
  return true;
}

// Rebuild a node's children only when what they show changed.
function show(node, key, build) {
  if (!changed(node, key)) return;
  const built = build();
  node.replaceChildren(...(Array.isArray(built) ? built : [built]));
}

function every(ms, fn) {
  fn();
  state.timers.push(setInterval(fn, ms));
}

function clearTimers() {
  for (const timer of state.timers) clearInterval(timer);
  state.timers = [];
}

// ------------------------------------------------------------------------------------------- the key
class KeyRefused extends Error {}

async function api(path, options = {}) {
  const headers = Object.assign({ 'X-API-Key': state.key || '' }, options.headers || {});
  const response = await fetch(path, Object.assign({}, options, { headers }));
  if (response.status === 401) {
    forgetKey('The controller refused the key.');
    throw new KeyRefused('key refused');
  }
  return response;
}

async function apiJson(path, options) {
  const response = await api(path, options);
  if (!response.ok && response.status !== 202) throw new Error(`${path}: HTTP ${response.status}`);
  return response.json();
}

function showLogin(message) {
  $('#login').hidden = false;
  $('#view').hidden = true;
  $('#forget-key').hidden = true;
  $('#key-error').textContent = message || '';
  $('#api-key').focus();
}

function forgetKey(message) {
  state.key = null;
  sessionStorage.removeItem(KEY_STORE);
  closeLive();
  clearTimers();
  showLogin(message);
}

async function submitKey(event) {
  event.preventDefault();
  const key = $('#api-key').value.trim();
  if (!key) return;
  const response = await fetch('/v1/plants', { headers: { 'X-API-Key': key } });
  if (response.status === 401) {
    $('#key-error').textContent = 'The controller refused this key.';
    return;
  }
  state.key = key;
  sessionStorage.setItem(KEY_STORE, key);
  $('#api-key').value = '';
  start();
}

// ---------------------------------------------------------------------------------- the push channel
function setLive(online, text) {
  const badge = $('#live-status');
  badge.className = `status ${online ? 'online' : 'offline'}`;
  badge.textContent = text;
}

async function openLive() {
  if (!state.key || (state.ws && state.ws.readyState <= 1)) return;
  let ticket;
  try {
    ticket = (await apiJson('/v1/dashboard/tickets', { method: 'POST' })).ticket;
  } catch (error) {
    if (!(error instanceof KeyRefused)) scheduleReconnect();
    return;
  }
  const scheme = location.protocol === 'https:' ? 'wss:' : 'ws:';
  const ws = new WebSocket(`${scheme}//${location.host}/v1/dashboard/live?ticket=${encodeURIComponent(ticket)}`);
  state.ws = ws;
  ws.onopen = () => {
    setLive(true, 'live');
    if (state.subscription) ws.send(JSON.stringify(state.subscription));
  };
  ws.onmessage = (event) => {
    const frame = JSON.parse(event.data);
    if (frame.type === 'fleet' && state.onFleet) state.onFleet(frame);
    else if (frame.type === 'plant' && state.onPlant) state.onPlant(frame);
  };
  ws.onclose = () => {
    if (state.ws === ws) state.ws = null;
    setLive(false, 'reconnecting');
    scheduleReconnect();
  };
}

function scheduleReconnect() {
  if (state.reconnect || !state.key) return;
  state.reconnect = setTimeout(() => { state.reconnect = null; openLive(); }, 1000);
}

function closeLive() {
  if (state.reconnect) clearTimeout(state.reconnect);
  state.reconnect = null;
  if (state.ws) { const ws = state.ws; state.ws = null; ws.onclose = null; ws.close(); }
  setLive(false, 'not connected');
}

function subscribe(subscription) {
  state.subscription = subscription;
  if (state.ws && state.ws.readyState === 1 && subscription) state.ws.send(JSON.stringify(subscription));
}

// ----------------------------------------------------------------------------------------- routing
function route() {
  if (!state.key) { showLogin(); return; }
  clearTimers();
  state.onFleet = null;
  state.onPlant = null;
  const parts = (location.hash || '#/fleet').slice(2).split('/').map(decodeURIComponent);
  for (const link of document.querySelectorAll('header nav a')) link.classList.remove('current');
  const view = $('#view');
  view.replaceChildren();
  if (parts[0] === 'plant' && parts[1]) plantView(view, parts[1]);
  else if (parts[0] === 'adaptation' && parts[1]) adaptationView(view, Number(parts[1]));
  else if (parts[0] === 'library') { $('#nav-library').classList.add('current'); libraryView(view, parts[1]); }
  else { $('#nav-fleet').classList.add('current'); fleetView(view); }
}

function start() {
  $('#login').hidden = true;
  $('#view').hidden = false;
  $('#forget-key').hidden = false;
  openLive();
  route();
}

// ------------------------------------------------------------------------------------------- fleet
function fleetView(root) {
  const body = el('tbody');
  root.append(
    el('div', { class: 'panel' },
      el('h2', { text: 'Fleet' }),
      el('table', { id: 'fleet-table' },
        el('thead', {}, el('tr', {},
          ...['plant', 'mode', 'active policy', 'steps', 'episode so far', 'last return', 'adaptation', 'progress']
            .map((name, index) => el('th', { text: name, class: index >= 3 && index <= 5 ? 'num' : null })))),
        body),
      el('p', { id: 'fleet-empty', class: 'muted', text: 'No plant has stepped yet.' })),
    el('div', { class: 'panel' }, el('h2', { text: 'Adaptations' }), el('div', { id: 'adaptations' })));
  state.onFleet = (frame) => renderFleet(body, frame.plants);
  subscribe({ view: 'fleet' });
  every(3000, refreshAdaptations);
}

// The active policy, and the candidate being fine-tuned while one flies instead.
function flying(plant) {
  const active = policyLink(plant.active_policy_id);
  if (plant.flying && plant.flying !== 'policy') {
    return [el('span', { text: `rule ${plant.flying}` }), el('span', { class: 'muted', text: ' (chosen by the gate; the active policy ' }),
      active, el('span', { class: 'muted', text: ' waits)' })];
  }
  if (plant.mode !== 'adapting' || plant.chosen_policy_id === null || plant.chosen_policy_id === undefined) return active;
  return [active, el('span', { class: 'muted', text: ' flying ' }), policyLink(plant.chosen_policy_id),
    el('span', { class: 'muted', text: ' (fine-tuned)' })];
}

function adaptationProgress(plant) {
  if (plant.finetune) {
    const { steps, budget, updates } = plant.finetune;
    return [progressBar(budget ? steps / budget : 0), ` fine-tuning ${steps}/${budget} (${updates} updates)`];
  }
  if (plant.mode === 'buffering') {
    return [progressBar(plant.buffer_fill / plant.buffer_size), ` buffer ${plant.buffer_fill}/${plant.buffer_size}`];
  }
  if (plant.mode === 'identifying' || plant.mode === 'ranking') return [plant.mode + '…'];
  return [el('span', { class: 'muted', text: '–' })];
}

function renderFleet(body, plants) {
  $('#fleet-empty').hidden = plants.length > 0;
  const rows = new Map([...body.children].map((row) => [row.dataset.plant, row]));
  plants.forEach((plant, index) => {
    let row = rows.get(plant.plant_id);
    if (!row) {
      row = el('tr', { 'data-plant': plant.plant_id },
        el('td', {}, el('a', { href: `#/plant/${encodeURIComponent(plant.plant_id)}`, text: plant.plant_id })),
        ...Array.from({ length: 7 }, () => el('td')));
      row.children[3].className = 'num'; row.children[4].className = 'num'; row.children[5].className = 'num';
      row.children[1].className = 'mode-cell';
    }
    if (body.children[index] !== row) body.insertBefore(row, body.children[index] || null);
    rows.delete(plant.plant_id);
    const cells = row.children;
    show(cells[1], plant.mode, () => modeBadge(plant.mode));
    show(cells[2], [plant.active_policy_id, plant.chosen_policy_id, plant.mode, plant.flying], () => flying(plant));
    cells[3].textContent = plant.steps;
    cells[4].textContent = fmt(plant.current_return, 1);
    cells[5].textContent = fmt(plant.recent_return, 1);
    show(cells[6], plant.adaptation_id, () => (plant.adaptation_id !== null && plant.adaptation_id > 0
      ? el('a', { href: `#/adaptation/${plant.adaptation_id}`, text: `#${plant.adaptation_id}` }) : '–'));
    show(cells[7], [plant.mode, plant.finetune, plant.buffer_fill], () => adaptationProgress(plant));
  });
  for (const stale of rows.values()) stale.remove();
}

async function refreshAdaptations() {
  const box = $('#adaptations');
  if (!box) return;
  const { adaptations } = await apiJson('/v1/adaptations');
  if (!changed(box, adaptations)) return;
  if (!adaptations.length) { box.replaceChildren(el('p', { class: 'muted', text: 'No fault event yet.' })); return; }
  const rows = adaptations.slice(-15).reverse().map((a) => el('tr', {},
    el('td', {}, el('a', { href: `#/adaptation/${a.id}`, text: `#${a.id}` })),
    el('td', { text: a.plant_id }),
    el('td', { text: a.status }),
    el('td', { text: faultName((a.progress || {}).diagnosis) }),
    el('td', { text: a.scorer || '–' }),
    el('td', {}, policyLink(a.chosen_policy_id)),
    el('td', {}, policyLink(a.resulting_policy_id)),
    el('td', { text: new Date(a.created_at).toLocaleTimeString() })));
  box.replaceChildren(el('table', {},
    el('thead', {}, el('tr', {}, ...['id', 'plant', 'status', 'diagnosis', 'scorer', 'chosen', 'consolidated', 'started']
      .map((name) => el('th', { text: name })))),
    el('tbody', {}, ...rows)));
}

function faultName(fault) {
  if (!fault) return 'unknown fault';
  const parts = fault.components || (Array.isArray(fault) ? fault : [fault]);
  return parts.map((c) => `${c.kind} tanks ${(c.tanks || []).join(',')} (${c.magnitude})`).join(' + ');
}

// ------------------------------------------------------------------------------------------- plant
function plantView(root, plantId) {
  state.plant = { id: plantId, samples: [], marks: [], episodes: [], current: null, live: null };
  root.append(
    el('div', { class: 'panel' },
      el('h2', {}, 'Plant ', el('span', { id: 'plant-id', text: plantId }), ' ', el('span', { id: 'plant-mode' })),
      el('div', { id: 'plant-summary', class: 'kv' })),
    el('div', { class: 'grid' },
      el('div', { class: 'panel' }, el('h3', { text: 'Tanks, valves and pumps' }), tanksPicture(),
        el('div', { id: 'fuel', class: 'kv' })),
      el('div', { class: 'panel' }, el('h3', { text: 'Reward components (last step, mean of last 50)' }),
        el('div', { id: 'components', class: 'components' }),
        el('h3', { text: 'Marks' }), el('ol', { id: 'marks' }))),
    el('div', { class: 'panel' }, el('h3', { text: 'Levels and reward' }),
      el('div', { class: 'legend', id: 'chart-legend' }), el('canvas', { id: 'chart', width: 1200, height: 380 })),
    el('div', { class: 'panel' }, el('h3', { text: 'Episode returns' }), el('div', { id: 'episodes' })));
  const legend = $('#chart-legend');
  TANK_COLOURS.forEach((colour, tank) => {
    const swatch = el('i');
    swatch.style.background = colour;
    legend.append(el('span', {}, swatch, `tank ${tank}`));
  });
  const rewardSwatch = el('i');
  rewardSwatch.style.background = '#1d2330';
  legend.append(el('span', {}, rewardSwatch, 'reward'), el('span', { class: 'muted', text: '| vertical lines: diagnosis and mode changes' }));
  state.onPlant = (frame) => { if (frame.plant_id === plantId) updatePlant(frame); };
  subscribe({ view: 'plant', plant_id: plantId });
}

function mergeFrame(data, frame) {
  if (frame.reset) { data.samples = []; data.marks = []; }
  data.samples.push(...frame.samples);
  if (data.samples.length > MAX_POINTS) data.samples.splice(0, data.samples.length - MAX_POINTS);
  data.marks.push(...frame.marks);
  if (frame.episodes) data.episodes = frame.episodes;
  data.current = frame.current_episode;
  data.live = frame.live;
}

function updatePlant(frame) {
  const data = state.plant;
  mergeFrame(data, frame);
  const live = data.live;
  show($('#plant-mode'), live.mode, () => modeBadge(live.mode));
  const summary = $('#plant-summary');
  if (!summary.children.length) {
    summary.append(
      el('dt', { text: 'active policy' }), el('dd', { id: 'plant-policy' }),
      el('dt', { text: 'steps answered' }), el('dd', { id: 'plant-steps' }),
      el('dt', { text: 'adaptation' }), el('dd', {}, el('span', { id: 'plant-adaptation-link' }), ' ',
        el('span', { id: 'plant-progress' })));
  }
  show($('#plant-policy'), [live.active_policy_id, live.chosen_policy_id, live.mode, live.flying], () => flying(live));
  $('#plant-steps').textContent = live.steps;
  show($('#plant-adaptation-link'), live.adaptation_id, () => (live.adaptation_id !== null && live.adaptation_id > 0
    ? el('a', { href: `#/adaptation/${live.adaptation_id}`, id: 'plant-adaptation', text: `#${live.adaptation_id}` })
    : 'none'));
  show($('#plant-progress'), [live.mode, live.finetune, live.buffer_fill], () => adaptationProgress(live));
  const last = data.samples[data.samples.length - 1];
  if (last) drawTanks(last);
  drawFuel(data, last);
  drawComponents(data.samples);
  drawMarks(data.marks);
  drawChart($('#chart'), data.samples, data.marks);
  drawEpisodes(data.episodes);
}

function tanksPicture() {
  const picture = svg('svg', { id: 'tanks', viewBox: '0 0 560 270', width: '100%' });
  const text = (x, y, content, cls) => {
    const node = svg('text', { x, y, 'text-anchor': 'middle' });
    if (cls) node.setAttribute('class', cls);
    node.textContent = content;
    return node;
  };
  picture.append(text(145, 11, 'left wing'), text(420, 11, 'right wing'));
  picture.append(svg('path', { class: 'pipe', d: 'M 45 168 H 520' })); // the shared conduit
  for (let tank = 0; tank < 6; tank += 1) {
    const x = 30 + tank * 85 + (tank >= 3 ? 20 : 0);
    const group = svg('g', { 'data-tank': tank });
    group.append(svg('rect', { class: 'fuel', x, y: 36, width: 60, height: 100, 'data-role': 'fuel' }));
    group.append(svg('rect', { class: 'tank-wall', x, y: 36, width: 60, height: 100 }));
    group.append(text(x + 30, 30, `tank ${tank}`));
    const value = text(x + 30, 90, '–', 'level-value');
    value.setAttribute('data-tank', tank);
    group.append(value);
    // the valve between the tank and the shared conduit
    group.append(svg('path', { class: 'pipe', d: `M ${x + 40} 136 V 160` }));
    group.append(svg('circle', { class: 'valve closed', cx: x + 40, cy: 168, r: 8, 'data-valve': tank }));
    // the tank's pump feeds its wing's engine
    group.append(svg('path', { class: 'pipe', d: `M ${x + 14} 136 V 222` }));
    group.append(svg('polygon', { class: 'pump', points: `${x + 6},206 ${x + 22},206 ${x + 14},192` }));
    picture.append(group);
  }
  for (const [x, label] of [[30, 'left engine'], [305, 'right engine']]) {
    picture.append(svg('rect', { class: 'engine', x, y: 222, width: 230, height: 36, rx: 6 }));
    picture.append(text(x + 115, 245, label));
  }
  return picture;
}

function drawTanks(sample) {
  for (let tank = 0; tank < 6; tank += 1) {
    const group = $(`#tanks g[data-tank="${tank}"]`);
    const level = Math.max(0, Math.min(1, sample.levels[tank]));
    const fuel = $('[data-role="fuel"]', group);
    fuel.setAttribute('y', 36 + 100 * (1 - level));
    fuel.setAttribute('height', 100 * level);
    $('.level-value', group).textContent = `${sample.levels[tank].toFixed(3)} m`;
    const valve = $('.valve', group);
    const open = sample.valves[tank] === 1;
    valve.setAttribute('class', `valve ${open ? 'open' : 'closed'}`);
    valve.setAttribute('data-state', open ? 'open' : 'closed');
  }
}

function drawFuel(data, last) {
  const current = data.current;
  $('#fuel').replaceChildren(
    el('dt', { text: 'valves' }), el('dd', { id: 'valves-text', text: last ? last.valves.map((v) => (v ? 'open' : 'closed')).join(' · ') : '–' }),
    el('dt', { text: 'fuel supplied (last step)' }), el('dd', { text: last ? `${fmt(last.supplied, 4)} m³` : '–' }),
    el('dt', { text: 'fuel supplied (this episode)' }), el('dd', { id: 'episode-supplied', text: current ? `${fmt(current.supplied, 3)} m³ over ${current.steps} steps` : '–' }),
    el('dt', { text: 'deficit (last step / episode mean)' }),
    el('dd', { id: 'deficit', text: last && last.components ? `${fmt(100 * last.components.deficit, 1)} % / ${fmt(100 * (current ? current.mean_deficit : 0), 1)} %` : '–' }),
    el('dt', { text: 'pumps' }), el('dd', { class: 'muted', text: 'not measured by the controller: it sees the total supplied and the deficit only' }));
}

function drawComponents(samples) {
  const rewarded = samples.filter((s) => s.components);
  const box = $('#components');
  if (!rewarded.length) { box.replaceChildren(el('p', { class: 'muted', text: 'no reward yet' })); return; }
  const last = rewarded[rewarded.length - 1];
  const recent = rewarded.slice(-50);
  const mean = (name) => recent.reduce((sum, s) => sum + s.components[name], 0) / recent.length;
  const rows = [['reward', last.reward, recent.reduce((sum, s) => sum + s.reward, 0) / recent.length, 0, 2.5, false]];
  for (const name of ['level', 'centre', 'spread', 'activity', 'deficit']) {
    rows.push([name, last.components[name], mean(name), name === 'centre' ? -1 : 0, 1, name === 'centre']);
  }
  box.replaceChildren(...rows.map(([name, value, average, lo, hi, signed]) => {
    const bar = el('span');
    const fraction = (v) => (Math.max(lo, Math.min(hi, v)) - lo) / (hi - lo);
    if (signed) {
      const zero = fraction(0);
      const at = fraction(value);
      bar.style.left = `${Math.min(zero, at) * 100}%`;
      bar.style.width = `${Math.abs(at - zero) * 100}%`;
    } else {
      bar.style.left = '0';
      bar.style.width = `${fraction(value) * 100}%`;
    }
    return el('div', { class: 'row', 'data-component': name },
      el('span', { text: name }), el('div', { class: `track${signed ? ' signed' : ''}` }, bar),
      el('span', { class: 'num', text: `${fmt(value, 3)} (${fmt(average, 2)})` }));
  }));
}

function markText(mark) {
  if (mark.kind === 'mode') return `mode → ${mark.label}`;
  if (mark.kind === 'diagnosis') return `diagnosis: ${mark.label}`;
  return `${mark.kind}: ${mark.label}`;
}

function drawMarks(marks) {
  const list = $('#marks');
  list.replaceChildren(...marks.slice(-40).map((mark) => el('li', { class: `mark mark-${mark.kind}`, 'data-label': mark.label },
    `${new Date(mark.time * 1000).toLocaleTimeString()}  ${markText(mark)}`)));
  list.scrollTop = list.scrollHeight;
}

function drawEpisodes(episodes) {
  const box = $('#episodes');
  if (!episodes.length) { box.replaceChildren(el('p', { class: 'muted', text: 'no episode finished yet' })); return; }
  box.replaceChildren(el('table', { id: 'episode-table' },
    el('thead', {}, el('tr', {}, ...['episode', 'return', 'steps', 'fuel supplied (m³)', 'mean deficit', 'policies', 'ended']
      .map((name) => el('th', { text: name })))),
    el('tbody', {}, ...episodes.slice(-10).reverse().map((e) => el('tr', {},
      el('td', { class: 'num', text: e.episode }), el('td', { class: 'num', text: fmt(e.return, 1) }),
      el('td', { class: 'num', text: e.steps }), el('td', { class: 'num', text: fmt(e.supplied, 2) }),
      el('td', { class: 'num', text: `${fmt(100 * e.mean_deficit, 1)} %` }),
      el('td', { text: e.policy_ids.map((id) => (id === null ? '–' : `#${id}`)).join(' → ') }),
      el('td', { text: e.complete ? 'terminated/truncated' : 'cut' }))))));
}

function fitCanvas(canvas) {
  const ratio = window.devicePixelRatio || 1;
  const width = canvas.clientWidth || canvas.width;
  const height = canvas.clientHeight || canvas.height;
  if (canvas.width !== Math.round(width * ratio)) canvas.width = Math.round(width * ratio);
  if (canvas.height !== Math.round(height * ratio)) canvas.height = Math.round(height * ratio);
  const context = canvas.getContext('2d');
  context.setTransform(ratio, 0, 0, ratio, 0, 0);
  context.clearRect(0, 0, width, height);
  context.font = '11px system-ui, sans-serif';
  return [context, width, height];
}

function drawChart(canvas, samples, marks) {
  const [ctx, width, height] = fitCanvas(canvas);
  if (samples.length < 2) { ctx.fillStyle = '#6b7385'; ctx.fillText('waiting for steps…', 10, 20); return; }
  const left = 44; const right = width - 10;
  const levelsTop = 10; const levelsBottom = height * 0.62;
  const rewardTop = levelsBottom + 24; const rewardBottom = height - 18;
  const first = samples[0].cursor; const lastCursor = samples[samples.length - 1].cursor;
  const x = (cursor) => left + ((cursor - first) / Math.max(1, lastCursor - first)) * (right - left);
  const rewards = samples.filter((s) => s.reward !== null).map((s) => s.reward);
  const rMin = Math.min(0, ...rewards); const rMax = Math.max(2.5, ...rewards);
  const yLevel = (v) => levelsBottom - v * (levelsBottom - levelsTop);
  const yReward = (v) => rewardBottom - ((v - rMin) / (rMax - rMin)) * (rewardBottom - rewardTop);
  // mode bands behind everything
  ctx.globalAlpha = 0.10;
  let bandStart = samples[0];
  for (let i = 1; i <= samples.length; i += 1) {
    const s = samples[i];
    if (!s || s.mode !== bandStart.mode) {
      ctx.fillStyle = MODE_COLOURS[bandStart.mode] || '#999';
      const end = s ? s.cursor : lastCursor;
      ctx.fillRect(x(bandStart.cursor), levelsTop, Math.max(1, x(end) - x(bandStart.cursor)), rewardBottom - levelsTop);
      bandStart = s;
    }
  }
  ctx.globalAlpha = 1;
  // axes
  ctx.strokeStyle = '#d9dde5'; ctx.fillStyle = '#6b7385'; ctx.lineWidth = 1;
  for (const v of [0, 0.5, 1]) {
    ctx.beginPath(); ctx.moveTo(left, yLevel(v)); ctx.lineTo(right, yLevel(v)); ctx.stroke();
    ctx.fillText(`${v.toFixed(1)} m`, 4, yLevel(v) + 4);
  }
  for (const v of [rMin, rMax]) {
    ctx.beginPath(); ctx.moveTo(left, yReward(v)); ctx.lineTo(right, yReward(v)); ctx.stroke();
    ctx.fillText(v.toFixed(1), 4, yReward(v) + 4);
  }
  ctx.fillText('reward', left + 2, rewardTop - 4);
  const span = `last ${lastCursor - first + 1} steps, episodes ${samples[0].episode}–${samples[samples.length - 1].episode}`;
  ctx.fillText(span, right - ctx.measureText(span).width, height - 4);
  // levels, one line per tank (a new episode starts a new segment)
  TANK_COLOURS.forEach((colour, tank) => {
    ctx.strokeStyle = colour; ctx.lineWidth = 1.5; ctx.beginPath();
    samples.forEach((s, i) => {
      const newEpisode = i === 0 || s.episode !== samples[i - 1].episode;
      if (newEpisode) ctx.moveTo(x(s.cursor), yLevel(s.levels[tank]));
      else ctx.lineTo(x(s.cursor), yLevel(s.levels[tank]));
    });
    ctx.stroke();
  });
  ctx.strokeStyle = '#1d2330'; ctx.lineWidth = 1.2; ctx.beginPath();
  let pen = false;
  for (const s of samples) {
    if (s.reward === null) { pen = false; continue; }
    if (pen) ctx.lineTo(x(s.cursor), yReward(s.reward)); else ctx.moveTo(x(s.cursor), yReward(s.reward));
    pen = true;
  }
  ctx.stroke();
  // marks: the diagnosis and every mode change
  let previousAt = -Infinity;
  let stagger = 0;
  for (const mark of marks) {
    if (mark.cursor < first || mark.cursor > lastCursor + 1) continue;
    const at = x(Math.min(mark.cursor, lastCursor));
    const colour = mark.kind === 'diagnosis' ? '#b3261e' : (MODE_COLOURS[mark.label] || '#555');
    ctx.strokeStyle = colour; ctx.fillStyle = colour; ctx.lineWidth = mark.kind === 'diagnosis' ? 2 : 1;
    ctx.setLineDash(mark.kind === 'diagnosis' ? [] : [4, 3]);
    ctx.beginPath(); ctx.moveTo(at, levelsTop); ctx.lineTo(at, rewardBottom); ctx.stroke();
    ctx.setLineDash([]);
    stagger = at - previousAt < 14 ? stagger + 1 : 0; // labels of marks close together do not overlap
    previousAt = at;
    ctx.save(); ctx.translate(at + 3, levelsTop + 4 + (stagger % 3) * 115); ctx.rotate(Math.PI / 2);
    ctx.fillText(mark.kind === 'diagnosis' ? `diagnosis ${mark.label}` : mark.label, 0, 0);
    ctx.restore();
  }
}

// -------------------------------------------------------------------------------------- adaptation
function adaptationView(root, adaptationId) {
  root.append(
    el('div', { class: 'panel' },
      el('h2', {}, `Adaptation #${adaptationId} `, el('span', { id: 'adaptation-status' })),
      el('dl', { id: 'adaptation-summary', class: 'kv' })),
    el('div', { class: 'grid' },
      el('div', { class: 'panel' }, el('h3', { text: 'Buffer' }), el('div', { id: 'buffer' })),
      el('div', { class: 'panel' }, el('h3', { text: 'The fault: diagnosis and identification' }), el('div', { id: 'identification' }))),
    el('div', { class: 'panel' }, el('h3', { text: 'Candidates' }), el('div', { id: 'candidates' })),
    el('div', { class: 'grid' },
      el('div', { class: 'panel' }, el('h3', { text: 'Fine-tuning (mean reward of each PPO rollout)' }), el('div', { id: 'finetune' }),
        el('canvas', { id: 'curve', width: 600, height: 240 })),
      el('div', { class: 'panel' }, el('h3', { text: 'Rehearsal, gate and live monitor' }), el('div', { id: 'gate' }))),
    el('div', { class: 'panel' }, el('h3', { text: 'Consolidated policy' }), el('div', { id: 'consolidated' })));
  let live = null;
  let plantId = null;
  state.onPlant = (frame) => { if (frame.plant_id === plantId) { live = frame.live; renderBuffer(null, live, adaptationId); } };
  let record = null;
  every(1500, async () => {
    record = await apiJson(`/v1/adaptations/${adaptationId}`);
    if (plantId !== record.plant_id) { plantId = record.plant_id; subscribe({ view: 'plant', plant_id: plantId }); }
    renderAdaptation(record, live);
  });
}

function renderAdaptation(a, live) {
  const progress = a.progress || {};
  show($('#adaptation-status'), a.status, () => el('span', { class: 'tag', text: a.status }));
  const summaryBox = $('#adaptation-summary');
  if (changed(summaryBox, [a.status, a.scorer, a.error, progress.extant_policy_id, a.updated_at])) summaryBox.replaceChildren(
    el('dt', { text: 'plant' }), el('dd', {}, el('a', { href: `#/plant/${encodeURIComponent(a.plant_id)}`, text: a.plant_id })),
    el('dt', { text: 'fault event' }), el('dd', { text: progress.event_id || '–' }),
    el('dt', { text: 'scorer' }), el('dd', { text: a.scorer || '–' }),
    el('dt', { text: 'extant policy' }), el('dd', {}, policyLink(progress.extant_policy_id)),
    el('dt', { text: 'started / updated' }), el('dd', { text: `${new Date(a.created_at).toLocaleTimeString()} / ${new Date(a.updated_at).toLocaleTimeString()}` }),
    ...(a.error ? [el('dt', { text: 'error' }), el('dd', { class: 'error', text: a.error })] : []));
  renderBuffer(a, live, a.id);
  renderIdentification(a);
  renderCandidates(a);
  renderFinetune(a);
  renderGate(progress);
  show($('#consolidated'), [a.resulting_policy_id, a.chosen_policy_id, a.status], () => (a.resulting_policy_id
    ? el('p', {}, 'Consolidated into the library as policy ', policyLink(a.resulting_policy_id),
      ', child of ', policyLink(a.chosen_policy_id), '.')
    : el('p', { class: 'muted', text: a.status === 'completed' ? 'completed without a consolidated policy' : 'not consolidated yet' })));
}

function renderBuffer(a, live, adaptationId) {
  const box = $('#buffer');
  if (!box) return;
  if (live && live.adaptation_id === adaptationId && live.mode === 'buffering') {
    box.replaceChildren(el('p', {}, progressBar(live.buffer_fill / live.buffer_size), ` ${live.buffer_fill} of ${live.buffer_size} transitions (live)`));
    return;
  }
  if (!a) return;
  const summary = a.buffer_summary;
  box.replaceChildren(summary
    ? el('dl', { class: 'kv' }, el('dt', { text: 'transitions' }), el('dd', { id: 'buffer-steps', text: summary.steps }),
      el('dt', { text: 'mean reward' }), el('dd', { text: fmt(summary.mean_reward) }),
      el('dt', { text: 'episode ends' }), el('dd', { text: summary.episode_ends }))
    : el('p', { class: 'muted', text: a.scorer === 'exact-match' ? 'no buffer: the library held a policy for exactly this fault' : 'filling…' }));
}

function renderIdentification(a) {
  const progress = a.progress || {};
  const items = [el('dt', { text: 'diagnosis' }), el('dd', { id: 'diagnosis', text: faultName(progress.diagnosis) })];
  const ident = a.identification;
  if (!ident) {
    items.push(el('dt', { text: 'identified' }), el('dd', { class: 'muted', text: 'no identification recorded (yet)' }));
  } else if (ident.error) {
    items.push(el('dt', { text: 'identified' }), el('dd', { class: 'error', text: `failed: ${ident.error}` }));
  } else {
    items.push(
      el('dt', { text: 'identified' }), el('dd', { id: 'identified', text: ident.fault ? (ident.fault.name || faultName(ident.fault)) : 'no fault (nominal)' }),
      el('dt', { text: 'explained by the twin' }), el('dd', { text: ident.explained === null ? '–' : (ident.explained ? 'yes' : 'no') }),
      el('dt', { text: 'agrees with the diagnosis' }), el('dd', { text: ident.diagnosis_agrees === null || ident.diagnosis_agrees === undefined ? '–' : (ident.diagnosis_agrees ? 'yes' : 'no') }),
      el('dt', { text: 'reward uses' }), el('dd', { text: ident.reward_params || '–' }));
    if (ident.residuals) {
      items.push(el('dt', { text: 'residuals' }), el('dd', { text: Object.entries(ident.residuals).map(([k, v]) => `${k} ${fmt(v, 4)}`).join(', ') }));
    }
    if (ident.unidentified && ident.unidentified.length) {
      items.push(el('dt', { text: 'not excited' }), el('dd', { text: ident.unidentified.join(', ') }));
    }
  }
  $('#identification').replaceChildren(el('dl', { class: 'kv' }, ...items));
}

function scoreInterval(entry) {
  if (Array.isArray(entry.interval) && entry.interval.length === 2) return entry.interval;
  for (const [lo, hi] of [['low', 'high'], ['lower', 'upper'], ['ci_low', 'ci_high'], ['score_low', 'score_high']]) {
    if (typeof entry[lo] === 'number' && typeof entry[hi] === 'number') return [entry[lo], entry[hi]];
  }
  return null;
}

function renderCandidates(a) {
  const box = $('#candidates');
  const scores = a.scores || [];
  if (!changed(box, [scores, a.chosen_policy_id, a.scorer])) return;
  if (!scores.length) { box.replaceChildren(el('p', { class: 'muted', text: a.scorer === 'exact-match' ? 'no ranking: exact match reused' : 'not ranked yet' })); return; }
  const ranked = scores.slice().sort((p, q) => (q.score ?? -Infinity) - (p.score ?? -Infinity));
  const values = ranked.flatMap((e) => [e.score, ...(scoreInterval(e) || [])]).filter((v) => typeof v === 'number');
  const hi = Math.max(...values);
  const lo = Math.min(...values) - 0.25 * ((hi - Math.min(...values)) || 1); // the lowest keeps a visible bar
  const span = hi - lo || 1;
  const rows = ranked.map((entry) => {
    const chosen = entry.policy_id === a.chosen_policy_id;
    const interval = scoreInterval(entry);
    const plot = svg('svg', { viewBox: '0 0 200 14', width: 200, height: 14 });
    const px = (v) => 4 + ((v - lo) / span) * 192;
    if (typeof entry.score === 'number') {
      plot.append(svg('rect', { x: 4, y: 3, width: Math.max(1, px(entry.score) - 4), height: 8, fill: chosen ? '#c4421f' : '#1f6fc4' }));
    }
    if (interval) {
      plot.append(svg('line', { x1: px(interval[0]), x2: px(interval[1]), y1: 7, y2: 7, stroke: '#1d2330', 'stroke-width': 1.5 }));
    }
    return el('tr', { class: chosen ? 'chosen candidate' : 'candidate', 'data-policy': entry.policy_id },
      el('td', {}, policyLink(entry.policy_id)), el('td', { text: entry.name }),
      el('td', { class: 'num score', text: fmt(entry.score, 4) }),
      el('td', { class: 'num', text: interval ? `[${fmt(interval[0], 3)}, ${fmt(interval[1], 3)}]` : '–' }),
      el('td', {}, plot), el('td', { text: chosen ? '← chosen' : '' }));
  });
  box.replaceChildren(el('table', { id: 'candidate-table' },
    el('thead', {}, el('tr', {}, ...['policy', 'name', 'score', 'interval', '', ''].map((n) => el('th', { text: n })))),
    el('tbody', {}, ...rows)));
}

function renderFinetune(a) {
  const progress = a.progress || {};
  if (!changed($('#finetune'), [progress.steps, progress.updates, progress.budget, progress.curve, a.chosen_policy_id])) return;
  $('#finetune').replaceChildren(el('p', {}, progressBar(progress.budget ? (progress.steps || 0) / progress.budget : 0),
    ` ${progress.steps ?? 0} of ${progress.budget ?? '?'} steps, ${progress.updates ?? 0} PPO updates, chosen policy `,
    policyLink(a.chosen_policy_id)));
  const curves = [{ name: 'fine-tuning (live)', colour: '#c4421f', points: (progress.curve || []).map((p) => [p.steps, p.mean_reward]) }];
  const rehearsal = progress.rehearsal && (progress.rehearsal.curve || progress.rehearsal);
  if (Array.isArray(rehearsal)) {
    curves.push({ name: 'rehearsal (twin)', colour: '#8a5cc4', points: rehearsal.filter((p) => p && typeof p === 'object').map((p) => [p.steps ?? p.timesteps, p.mean_reward ?? p.reward ?? p.return]) });
  }
  drawCurves($('#curve'), curves, 'steps', 'mean reward');
}

function drawCurves(canvas, curves, xLabel, yLabel) {
  const [ctx, width, height] = fitCanvas(canvas);
  const points = curves.flatMap((c) => c.points).filter(([px, py]) => typeof px === 'number' && typeof py === 'number');
  if (!points.length) { ctx.fillStyle = '#6b7385'; ctx.fillText('no PPO update yet', 10, 20); return; }
  const left = 48; const right = width - 10; const top = 18; const bottom = height - 24;
  const xs = points.map((p) => p[0]); const ys = points.map((p) => p[1]);
  const xMin = Math.min(0, ...xs); const xMax = Math.max(...xs, xMin + 1);
  let yMin = Math.min(...ys); let yMax = Math.max(...ys);
  if (yMax - yMin < 1e-6) { yMin -= 0.5; yMax += 0.5; }
  const x = (v) => left + ((v - xMin) / (xMax - xMin)) * (right - left);
  const y = (v) => bottom - ((v - yMin) / (yMax - yMin)) * (bottom - top);
  ctx.strokeStyle = '#d9dde5'; ctx.fillStyle = '#6b7385';
  ctx.strokeRect(left, top, right - left, bottom - top);
  ctx.fillText(yMax.toPrecision(4), 4, top + 4); ctx.fillText(yMin.toPrecision(4), 4, bottom);
  ctx.fillText(`${xLabel}: ${xMin} … ${xMax}`, left, height - 6); ctx.fillText(yLabel, left + 4, top - 4);
  curves.forEach((curve, index) => {
    const pts = curve.points.filter(([px, py]) => typeof px === 'number' && typeof py === 'number');
    ctx.strokeStyle = curve.colour; ctx.fillStyle = curve.colour; ctx.lineWidth = 1.8; ctx.beginPath();
    pts.forEach(([px, py], i) => (i ? ctx.lineTo(x(px), y(py)) : ctx.moveTo(x(px), y(py))));
    ctx.stroke();
    for (const [px, py] of pts) { ctx.beginPath(); ctx.arc(x(px), y(py), 2.5, 0, 2 * Math.PI); ctx.fill(); }
    if (pts.length) ctx.fillText(curve.name, right - 150, top + 14 + index * 14);
  });
}

function renderGate(progress) {
  const items = [];
  for (const key of ['rehearsal', 'gate', 'finetune_check', 'switch', 'monitor', 'rollback']) {
    const value = progress[key];
    if (value === undefined || value === null) continue;
    const shown = typeof value === 'object'
      ? Object.entries(value).filter(([, v]) => typeof v !== 'object' || v === null).map(([k, v]) => `${k}: ${typeof v === 'number' ? fmt(v, 3) : v}`).join(', ')
      : String(value);
    items.push(el('dt', { text: key }), el('dd', { text: shown || '(details above)' }));
  }
  $('#gate').replaceChildren(items.length ? el('dl', { class: 'kv' }, ...items)
    : el('p', { class: 'muted', text: 'this adaptation recorded no rehearsal, gate or monitor (the paper\'s path: rank, then fine-tune live)' }));
}

// ----------------------------------------------------------------------------------------- library
function libraryView(root, selected) {
  root.append(
    el('div', { class: 'grid' },
      el('div', { class: 'panel' }, el('h3', { text: 'Lineage (parent → child)' }), el('ul', { id: 'lineage', class: 'tree' })),
      el('div', { class: 'panel' }, el('h3', {}, 'Policy distances ',
        el('select', { id: 'metric', onchange: () => refreshDistances() },
          ...['jsd', 'vector-js', 'cosine', 'euclidean', 'l1'].map((m) => el('option', { value: m, text: m })))),
      el('p', { id: 'distances-status', class: 'muted', text: 'computing…' }),
      el('canvas', { id: 'heatmap', width: 560, height: 520 }))),
    el('div', { class: 'panel' }, el('h3', { text: 'Policies' }), el('div', { id: 'policies' })));
  every(4000, async () => {
    const { policies } = await apiJson('/v1/policies');
    renderPolicies(policies, selected);
    renderLineage(policies, selected);
  });
  every(3000, refreshDistances);
}

function renderPolicies(policies, selected) {
  if (!changed($('#policies'), [policies, selected])) return;
  $('#policies').replaceChildren(el('table', { id: 'policy-table' },
    el('thead', {}, el('tr', {}, ...['id', 'name', 'fault', 'category', 'status', 'parent', 'mean return', 'created']
      .map((n) => el('th', { text: n })))),
    el('tbody', {}, ...policies.map((p) => el('tr', { 'data-policy': p.id, class: String(p.id) === selected ? 'chosen' : '' },
      el('td', { text: `#${p.id}` }), el('td', { text: p.name }), el('td', { text: p.fault_name || '–' }),
      el('td', { text: p.category || '–' }), el('td', {}, el('span', { class: `tag ${p.status}`, text: p.status })),
      el('td', {}, p.parent_id ? policyLink(p.parent_id) : '–'), el('td', { class: 'num', text: fmt(p.mean_return, 1) }),
      el('td', { text: new Date(p.created_at).toLocaleString() }))))));
}

function renderLineage(policies, selected) {
  const byId = new Map(policies.map((p) => [p.id, p]));
  const children = new Map();
  for (const p of policies) {
    const parent = p.parent_id !== null && byId.has(p.parent_id) ? p.parent_id : null;
    if (!children.has(parent)) children.set(parent, []);
    children.get(parent).push(p);
  }
  const node = (p) => {
    const kids = children.get(p.id) || [];
    return el('li', { 'data-policy': p.id, class: String(p.id) === selected ? 'chosen' : '' },
      el('a', { href: `#/library/${p.id}`, text: `#${p.id} ${p.name}` }), ' ',
      el('span', { class: 'muted', text: p.fault_name || '' }), ' ', el('span', { class: `tag ${p.status}`, text: p.status }),
      kids.length ? el('ul', {}, ...kids.map(node)) : null);
  };
  if (changed($('#lineage'), [policies, selected])) $('#lineage').replaceChildren(...(children.get(null) || []).map(node));
}

async function refreshDistances() {
  const metric = $('#metric') ? $('#metric').value : 'jsd';
  const result = await apiJson(`/v1/library/distances?metric=${encodeURIComponent(metric)}`);
  const status = $('#distances-status');
  if (!status) return;
  if (result.status === 'computing') { status.textContent = `computing ${metric} distances in the background…`; return; }
  if (result.status === 'failed') { status.textContent = result.error; status.className = 'error'; return; }
  status.className = 'muted';
  status.textContent = `${metric}, normalised to [0, 1]; states: ${result.buffer.steps} steps of policy #${result.buffer.policy_id} on the nominal plant`;
  drawHeatmap($('#heatmap'), result);
}

function heat(v) {
  // white (0) to dark blue (1)
  const t = Math.max(0, Math.min(1, v));
  const r = Math.round(247 - t * (247 - 8)); const g = Math.round(251 - t * (251 - 48)); const b = Math.round(255 - t * (255 - 107));
  return `rgb(${r},${g},${b})`;
}

function drawHeatmap(canvas, result) {
  const [ctx, width, height] = fitCanvas(canvas);
  const names = result.policies.map((p) => `#${p.id} ${p.name}`);
  const n = names.length;
  const labelWidth = Math.min(170, 10 + Math.max(...names.map((s) => ctx.measureText(s).width)));
  const size = Math.min(width - labelWidth - 60, height - labelWidth - 10);
  const cell = size / n;
  const left = labelWidth; const top = 10;
  result.matrix.forEach((row, i) => row.forEach((v, j) => {
    ctx.fillStyle = heat(v);
    ctx.fillRect(left + j * cell, top + i * cell, cell + 0.5, cell + 0.5);
    if (cell > 26) { ctx.fillStyle = v > 0.55 ? '#fff' : '#1d2330'; ctx.fillText(v.toFixed(2), left + j * cell + 3, top + i * cell + cell / 2 + 4); }
  }));
  ctx.fillStyle = '#1d2330';
  names.forEach((name, i) => {
    ctx.fillText(name, 2, top + i * cell + cell / 2 + 4, labelWidth - 6);
    ctx.save(); ctx.translate(left + i * cell + cell / 2 + 4, top + size + 6); ctx.rotate(Math.PI / 2);
    ctx.fillText(name, 0, 0, labelWidth - 6); ctx.restore();
  });
  for (let k = 0; k <= 10; k += 1) {
    ctx.fillStyle = heat(1 - k / 10);
    ctx.fillRect(left + size + 14, top + (k * size) / 11, 16, size / 11 + 1);
  }
  ctx.fillStyle = '#1d2330';
  ctx.fillText('1', left + size + 34, top + 10); ctx.fillText('0', left + size + 34, top + size);
}

// ---------------------------------------------------------------------------------------- start-up
window.addEventListener('hashchange', route);
window.addEventListener('DOMContentLoaded', () => {
  $('#key-form').addEventListener('submit', submitKey);
  $('#forget-key').addEventListener('click', () => forgetKey('Key forgotten.'));
  if (state.key) start(); else showLogin();
});
