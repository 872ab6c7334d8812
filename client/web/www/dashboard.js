// The experimenter's dashboard (docs/study.md): reads the study API with the admin token,
// follows the server-sent stream (/study/api/stream) for live updates, and draws the chosen
// session's avatar from above; says so when the server restarted (its instance id changed since
// this tab last saw it). Test hook: `window.dashboard`.
import qrcode from './vendor/qrcode.mjs';

const TOKEN_KEY = 'touchwalker.admin';
const $ = (id) => document.getElementById(id);

let adminToken = '';
try { adminToken = sessionStorage.getItem(TOKEN_KEY) || ''; } catch { adminToken = ''; }
// `#admin=TOKEN` (a fragment: never sent to the server, never in its logs) opens the page directly.
const fragment = new URLSearchParams(location.hash.slice(1));
if (fragment.get('admin')) {
  adminToken = fragment.get('admin');
  history.replaceState(null, '', location.pathname);
}

const state = { data: null, selected: null, streamOpen: false, updates: 0, recordings: [], error: '', restartedMs: null };
const SERVER_KEY = 'touchwalker.dashboard.server';

function headers(extra = {}) {
  return adminToken ? { Authorization: `Bearer ${adminToken}`, ...extra } : extra;
}

async function api(path, { method = 'GET', body } = {}) {
  const response = await fetch(`study/api/${path}`, {
    method,
    headers: headers(body === undefined ? {} : { 'Content-Type': 'application/json' }),
    body: body === undefined ? undefined : JSON.stringify(body),
    cache: 'no-store',
  });
  const text = await response.text();
  // 401: no token or a wrong one; 403: this address may not use the API without one (behind a
  // proxy, with no admin_token set): both show the server's reason and the token field.
  if (response.status === 401 || response.status === 403) {
    showLogin(text.trim());
    throw new Error(text.trim());
  }
  if (!response.ok) throw new Error(text.trim() || `${response.status}`);
  return text ? JSON.parse(text) : null;
}

function showError(message) {
  state.error = message;
  $('error').hidden = !message;
  $('error').textContent = message;
}

function showLogin(message) {
  $('login').hidden = false;
  $('dashboard').hidden = true;
  if (message) showError(message);
}

$('login-form').addEventListener('submit', (e) => {
  e.preventDefault();
  adminToken = $('admin-token').value.trim();
  try { sessionStorage.setItem(TOKEN_KEY, adminToken); } catch { /* private mode */ }
  start();
});

function el(tag, text, className) {
  const e = document.createElement(tag);
  if (text !== undefined) e.textContent = text;
  if (className) e.className = className;
  return e;
}

function button(label, action, disabled = false, className = '') {
  const b = el('button', label, className);
  b.type = 'button';
  b.disabled = disabled;
  b.addEventListener('click', action);
  return b;
}

const SHORT = { touchwalker: 'TW', joystick: 'VJ' };

function stepText(step) {
  if (!step) return 'all done';
  const what = step.reference ? `${step.kind} ${step.reference}` : step.kind;
  return step.condition ? `${what} (${SHORT[step.condition] ?? step.condition})` : what;
}

async function control(label, action) {
  try {
    await api(`participants/${encodeURIComponent(label)}/${action}`, { method: 'POST' });
    showError('');
    await refresh();
  } catch (e) {
    showError(`${label}: ${e.message}`);
  }
}

// Where the tablets reach this server (the dashboard may be open as localhost).
const JOIN_BASE_KEY = 'touchwalker.joinBase';
let joinBase = location.origin;
try { joinBase = localStorage.getItem(JOIN_BASE_KEY) || location.origin; } catch { /* private mode */ }
function showJoinBase() {
  $('join-base').value = joinBase;
  const host = new URL(joinBase).hostname;
  $('join-hint').textContent = ['localhost', '127.0.0.1', '::1', '[::1]'].includes(host)
    ? 'tablets cannot reach localhost: put the address they use for this machine' : '';
}
$('join-base').addEventListener('change', () => {
  try {
    joinBase = new URL($('join-base').value.trim()).origin;
    localStorage.setItem(JOIN_BASE_KEY, joinBase);
  } catch {
    showError(`"${$('join-base').value}" is not an address like http://lab-pc:8620`);
  }
  showJoinBase();
  rowKeys.clear();
  render();
});
showJoinBase();

function joinUrl(p) {
  return new URL(p.join, joinBase).href;
}

function qrImage(text) {
  const qr = qrcode(0, 'M');
  qr.addData(text);
  qr.make();
  const img = el('img', undefined, 'qr');
  img.src = qr.createDataURL(3, 2);
  img.alt = 'QR code of the join link';
  return img;
}

/** Rows are rebuilt only when a participant changed, so typing notes is not interrupted. */
const rowKeys = new Map();
function renderParticipants(participants) {
  const body = $('participants').querySelector('tbody');
  const seen = new Set();
  for (const p of participants) {
    seen.add(p.participant);
    const key = JSON.stringify([p.status, p.current, p.order, p.region_scale, p.join]);
    let row = body.querySelector(`tr[data-participant="${CSS.escape(p.participant)}"]`);
    if (row && rowKeys.get(p.participant) === key) continue;
    rowKeys.set(p.participant, key);
    const fresh = el('tr');
    fresh.dataset.participant = p.participant;
    fresh.append(el('td', p.participant));
    fresh.append(el('td', p.order.map((c) => SHORT[c] ?? c).join(' → ')));
    fresh.append(el('td', p.status, `status status-${p.status}`));
    const step = p.steps[p.current];
    const stepCell = el('td', `${Math.min(p.current + 1, p.steps.length)}/${p.steps.length} ${stepText(step)}`);
    if (p.region_scale) stepCell.append(el('div', `region ×${p.region_scale}`, 'muted'));
    fresh.append(stepCell);
    const controls = el('td');
    controls.append(
      button('Start', () => control(p.participant, 'start'), p.status !== 'waiting', 'primary'),
      button(p.status === 'paused' ? 'Resume' : 'Pause', () => control(p.participant, p.status === 'paused' ? 'resume' : 'pause'),
        !(p.status === 'running' || p.status === 'paused')),
      button('Advance', () => {
        if (confirm(`Skip the rest of ${p.participant}'s step "${stepText(step)}" and move them on to the next step?`)) control(p.participant, 'advance');
      }, p.status === 'done'),
    );
    fresh.append(controls);
    const notesCell = el('td');
    const notes = el('textarea', undefined, 'notes');
    notes.value = row?.querySelector('textarea')?.value ?? p.notes ?? '';
    notes.placeholder = 'notes';
    notes.addEventListener('change', async () => {
      try {
        await api(`participants/${encodeURIComponent(p.participant)}/notes`, { method: 'POST', body: { notes: notes.value } });
        showError('');
      } catch (e) {
        showError(`${p.participant} notes: ${e.message}`);
      }
    });
    notesCell.append(notes);
    fresh.append(notesCell);
    const join = el('td');
    if (p.join) {
      const url = joinUrl(p);
      const link = el('a', 'join link', 'join');
      link.href = url;
      link.target = '_blank';
      join.append(qrImage(url), el('br'), link, el('br'));
    } else {
      // Issued before the server restarted: it still works, but only its hash was kept.
      join.append(el('div', 'link from before the restart: still works, cannot be shown again', 'muted link-kept'));
    }
    join.append(button('New link', () => {
      if (confirm(`Give ${p.participant} a new link? The one they have stops working.`)) control(p.participant, 'link');
    }, p.status === 'done', 'new-link'));
    fresh.append(join);
    if (row) row.replaceWith(fresh);
    else body.append(fresh);
  }
  for (const row of [...body.querySelectorAll('tr')]) {
    if (!seen.has(row.dataset.participant)) row.remove();
  }
}

function ms(v) {
  return v === null || v === undefined ? '–' : v.toFixed(1);
}

function renderSessions(sessions) {
  const body = $('sessions').querySelector('tbody');
  body.replaceChildren();
  for (const s of sessions) {
    const row = el('tr');
    row.dataset.session = s.session_id;
    if (state.selected === s.session_id) row.className = 'selected';
    row.append(
      el('td', s.participant ?? '(none)'),
      el('td', SHORT[s.condition] ?? s.condition),
      el('td', [s.task, s.stage].filter(Boolean).join(' · ') || '–'),
      el('td', `${ms(s.latency_p50_ms)} / ${ms(s.latency_p99_ms)} ms`),
      el('td', s.pose_rate_hz.toFixed(1)),
      el('td', String(s.frames)),
      el('td', `${s.frames_lost + s.events_lost}${s.ended_ms ? ' · ended' : ''}`),
    );
    row.addEventListener('click', () => { state.selected = s.session_id; draw(); renderSessions(state.data.sessions); });
    body.append(row);
  }
  if (!state.selected && sessions.length) state.selected = sessions[0].session_id;
}

/** The chosen session from above: a 1 m grid around the avatar, its path, its heading. */
function draw() {
  const canvas = $('view');
  const g = canvas.getContext('2d');
  const { width, height } = canvas;
  g.fillStyle = '#0f1418';
  g.fillRect(0, 0, width, height);
  const s = state.data?.sessions.find((x) => x.session_id === state.selected);
  $('view-label').textContent = s ? `${s.participant ?? ''} ${SHORT[s.condition] ?? s.condition} ${s.stage ?? ''}` : '';
  if (!s) return;
  const pxPerM = 40;
  const [cx, cz] = s.position_m;
  // World x to the right, world z up the screen.
  const at = (x, z) => [width / 2 + (x - cx) * pxPerM, height / 2 - (z - cz) * pxPerM];
  g.strokeStyle = '#24303a';
  g.lineWidth = 1;
  for (let k = Math.floor(cx - 6); k <= cx + 6; k++) {
    const [x] = at(k, 0);
    g.beginPath(); g.moveTo(x, 0); g.lineTo(x, height); g.stroke();
  }
  for (let k = Math.floor(cz - 6); k <= cz + 6; k++) {
    const [, y] = at(0, k);
    g.beginPath(); g.moveTo(0, y); g.lineTo(width, y); g.stroke();
  }
  g.strokeStyle = '#4fa3ff';
  g.lineWidth = 2;
  g.beginPath();
  s.trail.forEach(([x, z], i) => { const [px, py] = at(x, z); if (i) g.lineTo(px, py); else g.moveTo(px, py); });
  g.stroke();
  const [px, py] = at(cx, cz);
  const h = s.heading_rad;
  // Heading 0 faces +z (up the screen); positive turns left.
  const fx = -Math.sin(h);
  const fz = Math.cos(h);
  g.fillStyle = s.contacts[0] || s.contacts[1] ? '#2ad17f' : '#f2c14e';
  g.beginPath(); g.arc(px, py, 8, 0, Math.PI * 2); g.fill();
  g.strokeStyle = '#fff';
  g.lineWidth = 3;
  g.beginPath(); g.moveTo(px, py); g.lineTo(px + fx * 24, py - fz * 24); g.stroke();
}

/** The server's instance changed since this tab (or an earlier page of it) saw it: a restart. */
function noticeRestart(server) {
  if (!server) return;
  let known = null;
  try { known = JSON.parse(sessionStorage.getItem(SERVER_KEY) || 'null'); } catch { known = null; }
  if (known && known.instance !== server.instance) state.restartedMs = server.opened_ms;
  try { sessionStorage.setItem(SERVER_KEY, JSON.stringify(server)); } catch { /* private mode */ }
  const banner = $('restart-banner');
  banner.hidden = state.restartedMs === null;
  if (state.restartedMs !== null) {
    const at = new Date(state.restartedMs).toLocaleTimeString();
    $('restart-text').textContent = `The server restarted at ${at}. Every participant's link still works (the recording keeps `
      + 'it, as a hash) and their pages go on where they were by themselves. Links from before the restart cannot be '
      + 'shown again: "New link" gives one (the old one then stops working).';
  }
}

function render() {
  const data = state.data;
  if (!data) return;
  noticeRestart(data.server);
  $('title').textContent = `${data.study.title} · ${data.study.id}${data.study.ended ? ' · ENDED' : ''}`;
  $('end-study').disabled = data.study.ended;
  renderParticipants(data.participants);
  renderSessions(data.sessions);
  draw();
}

async function refresh() {
  state.data = await api('state');
  render();
}

async function refreshRecordings() {
  try {
    state.recordings = await api('recordings');
  } catch (e) {
    showError(`recordings: ${e.message}`);
    return;
  }
  const body = $('recordings').querySelector('tbody');
  body.replaceChildren();
  for (const r of state.recordings) {
    const row = el('tr');
    const downloads = el('td');
    for (const format of ['bvh', 'csv', 'jsonl']) {
      downloads.append(button(format, () => download(`recordings/${encodeURIComponent(r.session_id)}/${format}`, `${r.session_id}.${format}`)));
    }
    // A recording's row (the API's SessionSummary): the session's start fields at the top level.
    row.dataset.session = r.session_id;
    row.append(
      el('td', r.session_id), el('td', r.participant ?? ''), el('td', SHORT[r.condition] ?? r.condition),
      el('td', String(r.frames)), el('td', String(r.marks)), el('td', r.end_reason ?? (r.ended_ms ? 'yes' : 'live')), downloads,
    );
    body.append(row);
  }
}

/** Downloads an admin resource (the token goes in a header, so not a plain link). */
async function download(path, name) {
  const response = await fetch(`study/api/${path}`, { headers: headers(), cache: 'no-store' });
  if (!response.ok) {
    showError(`${name}: ${(await response.text()).trim()}`);
    return;
  }
  const url = URL.createObjectURL(await response.blob());
  const a = el('a');
  a.href = url;
  a.download = name;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
}

/** Follows the server-sent stream (fetch, so the token can go in a header); reconnects. */
async function follow() {
  for (;;) {
    try {
      const response = await fetch('study/api/stream', { headers: headers(), cache: 'no-store' });
      if (!response.ok) throw new Error((await response.text()).trim());
      state.streamOpen = true;
      $('live-state').textContent = 'live';
      const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
      let buffer = '';
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buffer += value;
        let end;
        while ((end = buffer.indexOf('\n\n')) >= 0) {
          const message = buffer.slice(0, end);
          buffer = buffer.slice(end + 2);
          const data = message.split('\n').filter((l) => l.startsWith('data: ')).map((l) => l.slice(6)).join('\n');
          if (!data) continue;
          state.data = JSON.parse(data);
          state.updates += 1;
          render();
        }
      }
    } catch (e) {
      $('live-state').textContent = `reconnecting (${e.message})`;
    }
    state.streamOpen = false;
    await new Promise((resolve) => setTimeout(resolve, 1000));
  }
}

$('create').addEventListener('click', async () => {
  const label = $('new-label').value.trim();
  try {
    await api('participants', { method: 'POST', body: label ? { label } : {} });
    $('new-label').value = '';
    showError('');
    await refresh();
  } catch (e) {
    showError(`new participant: ${e.message}`);
  }
});
$('end-study').addEventListener('click', async () => {
  if (!confirm('End the study? Every participant link stops working.')) return;
  try {
    await api('end', { method: 'POST' });
    await refresh();
  } catch (e) {
    showError(e.message);
  }
});
$('answers-csv').addEventListener('click', (e) => { e.preventDefault(); download('answers.csv', 'answers.csv'); });
$('refresh-recordings').addEventListener('click', refreshRecordings);
$('restart-ok').addEventListener('click', () => { state.restartedMs = null; $('restart-banner').hidden = true; });

let following = false;
async function start() {
  try {
    await refresh();
  } catch (e) {
    // A refusal shows the token field; anything else (server down) says so instead of "connecting…".
    if ($('login').hidden) showError(`The study API does not answer: ${e.message}`);
    $('live-state').textContent = 'not connected';
    return;
  }
  $('login').hidden = true;
  $('dashboard').hidden = false;
  showError('');
  refreshRecordings();
  if (!following) {
    following = true;
    follow();
  }
}

window.dashboard = {
  state: () => ({
    loaded: Boolean(state.data), streamOpen: state.streamOpen, updates: state.updates, error: state.error,
    participants: state.data?.participants ?? [], sessions: state.data?.sessions ?? [], selected: state.selected,
    recordings: state.recordings.length, restartedMs: state.restartedMs, server: state.data?.server ?? null,
  }),
  select(sessionId) { state.selected = sessionId; render(); },
  refreshRecordings,
};

start();
