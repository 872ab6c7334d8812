// The page's glue: loads the wasm client core, feeds touches on the region (or, in the joystick
// condition, the movement stick) and the joystick to it, runs the display-rate loop (interpolated
// pose -> three.js), the top bar (connection state; the experimenter's figures behind a setting),
// the one instruction line, the first-run guide, the wake lock, and the test hook
// `window.touchwalker`. The WebSocket and its states are connection.js's, the layout layout.js's.
import init, { WebClient } from './pkg/touchwalker_web.js';
import { View } from './view.js';
import { Link } from './connection.js';
import { Guide } from './guide.js';
import { controlRects, fitLayout } from './layout.js';
import { bindSettingsPanel, cssPxPerCm, loadSettings, socketUrl } from './settings.js';
import { Tasks } from './tasks.js';
import { Study } from './study.js';

const CLIENT_NAME = 'touchwalker-web 0.1';
/** Inputs go out on every touch change and at least this often (ms). */
const INPUT_INTERVAL_MS = 25;

// A study participant's join link (study.js): read before the settings, so its token stays out of them.
const study = await Study.join();
const settings = loadSettings();
if (study) study.applyTo(settings);
const dom = {
  region: document.getElementById('region'),
  joystick: document.getElementById('joystick'),
  knob: document.querySelector('#joystick .knob'),
  moveStick: document.getElementById('move-stick'),
  moveKnob: document.querySelector('#move-stick .knob'),
  connection: document.getElementById('hud-connection'),
  connectionText: document.querySelector('#hud-connection .text'),
  figures: document.getElementById('hud-figures'),
  regionFigure: document.getElementById('hud-region'),
  instruction: document.getElementById('instruction'),
  topBar: document.getElementById('top-bar'),
  bannerText: document.getElementById('banner-text'),
  bannerAction: document.getElementById('banner-action'),
  fps: document.getElementById('hud-fps'),
  latency: document.getElementById('hud-latency'),
  tick: document.getElementById('hud-tick'),
  banner: document.getElementById('banner'),
};

const wasm = await init();
let client = newClient();
const view = new View(document.getElementById('view'), client.region_ground_side_m());
view.setTerrain(client.terrain_xs(), client.terrain_zs(), client.terrain_heights());
view.setGroundHeight((x, z) => client.ground_height_at(x, z));

// --- connection ---------------------------------------------------------------------------------
function newClient() {
  return new WebClient(CLIENT_NAME, settings.token, settings.participant, settings.session, settings.scale, settings.condition);
}

const link = new Link({
  url: () => socketUrl(settings),
  client: () => client,
  renewClient() {
    client.free();
    client = newClient();
    client.set_region_scale(settings.scale);
  },
  onHello(message) {
    view.setSkeleton(message.names, message.parents, message.offsets);
    if (!message.resumed) {
      view.clearFootMarks();
      tasks.sessionRenewed();
    }
  },
  onChange: showConnection,
  onPose(message) {
    planJustInTime();
    if (message.latency_ms !== null) latencies.push(message.latency_ms);
    if (latencies.length > 4096) latencies.splice(0, 2048);
  },
  // A study page's token is its join link's: only the experimenter can give a working one.
  tokenHint: study ? 'Ask the experimenter for a new link.' : 'Check the study token in the settings.',
});

/** What the participant reads about the connection: the state in the top bar, a banner. */
const STATE_LABELS = {
  connecting: 'Connecting…', connected: 'Connected', reconnecting: 'Reconnecting…', stopped: 'Server stopped — waiting', ended: 'Not connected',
};
function showConnection() {
  dom.connection.className = `state-${link.state}`;
  dom.connectionText.textContent = STATE_LABELS[link.state] ?? link.state;
  let text = link.message;
  let kind = link.state === 'ended' ? 'error' : '';
  if (link.state === 'connected' || (link.state === 'connecting' && !text)) {
    text = link.noticeText;
    kind = link.notice === 'new_session' ? '' : 'info';
  }
  dom.banner.hidden = !text;
  dom.banner.className = kind;
  dom.bannerText.textContent = text;
  // Never a dead page: a refusal offers the settings, a long wait a retry now.
  const action = link.state === 'ended' ? 'Open the settings' : link.state !== 'connected' && link.attempts >= 3 ? 'Try now' : '';
  dom.bannerAction.hidden = !action;
  dom.bannerAction.textContent = action;
  showInstruction();
  updateWakeLock();
}
dom.bannerAction.addEventListener('click', () => {
  if (link.state === 'ended') document.getElementById('open-settings').click();
  else link.retryNow();
});

/** A new session (settings changed): say bye on the old one, then start afresh. */
function restartSession() {
  const bye = client.bye_frame('settings changed');
  client.free();
  client = newClient();
  client.set_region_scale(settings.scale);
  view.clearFootMarks();
  guide.show();
  link.restart(bye);
}

// --- layout, instruction line, guide -------------------------------------------------------
const guide = new Guide({
  region: dom.region, joystick: dom.joystick, moveStick: dom.moveStick, onHide: () => showInstruction(),
});
/** The study tasks (made below, once the layout is up). */
let tasks = null;
let layoutNow = { regionPx: 0, wantedPx: 0, stickPx: 0, clamped: false, portrait: false };

function applyLayout() {
  const joystickCondition = settings.condition === 'joystick';
  document.body.classList.toggle('condition-joystick', joystickCondition);
  dom.moveStick.hidden = !joystickCondition;
  dom.region.setAttribute('aria-hidden', String(joystickCondition));
  document.body.classList.toggle('left-handed', settings.hand === 'left');
  document.body.classList.toggle('right-handed', settings.hand !== 'left');
  dom.figures.hidden = !settings.experimenter;
  layoutNow = fitLayout(settings, { topBar: dom.topBar });
  const cm = layoutNow.regionPx / cssPxPerCm(settings);
  dom.regionFigure.textContent = `region ${cm.toFixed(2)} cm${settings.devicePxPerCm > 0 ? '' : ' (uncalibrated)'}${layoutNow.clamped ? ', shrunk to fit' : ''}`;
  client.set_region_scale(settings.scale);
  showInstruction();
}

/** One instruction line for what is on screen now. */
function showInstruction() {
  const joystickCondition = settings.condition === 'joystick';
  const side = settings.hand === 'left' ? 'left' : 'right';
  let text;
  if (!document.getElementById('settings').hidden) text = 'Settings: changes apply with Apply.';
  else if (!document.getElementById('calibration').hidden) text = 'Match the green box to a bank card.';
  else if (link.state !== 'connected') text = link.state === 'ended' ? 'Ask the experimenter.' : 'Please wait…';
  else if (tasks?.facingFixed()) {
    // The facing stick is hidden on a fixed-facing stage: nothing about turning.
    text = joystickCondition ? `Push the ${side} stick where to walk; your facing stays.` : 'Walk two fingers on the square; your facing stays.';
  } else if (guide.shown) {
    text = joystickCondition
      ? `Push the ${side} stick to walk; the other turns.`
      : 'Walk two fingers on the square, like legs. Thumb on the circle turns.';
  } else text = joystickCondition ? 'Stick: walk. Other stick: turn.' : 'Fingers walk · thumb turns';
  if (dom.instruction.textContent !== text) dom.instruction.textContent = text;
}

addEventListener('resize', applyLayout);
screen.orientation?.addEventListener?.('change', applyLayout);
bindSettingsPanel(settings, {
  onLayout: applyLayout,
  onSession: restartSession,
  onShowGuide: () => { guide.show(); showInstruction(); },
});
for (const id of ['settings', 'calibration']) {
  new MutationObserver(showInstruction).observe(document.getElementById(id), { attributes: true, attributeFilter: ['hidden'] });
}
applyLayout();
guide.show();

// The study tasks (tasks.js): picker, scenes, stage HUD; the rules run in the client core.
tasks = new Tasks({
  client: () => client,
  view,
  send: (bytes) => link.socket?.readyState === WebSocket.OPEN && (link.socket.send(bytes), true),
  condition: () => settings.condition,
  setRegionScale: (scale) => { settings.scale = scale; applyLayout(); study?.regionChosen(scale); },
  picker: !study,
  regionScales: () => study?.info?.region_sizes ?? null,
  onTaskDone: study ? () => study.taskDone() : null,
  onStage: study ? (index) => study.stageReached(index) : null,
  relayout: () => applyLayout(),
});
study?.start({ tasks, leaving: () => link.socket?.readyState === WebSocket.OPEN && link.socket.send(client.bye_frame('study step done')) });

// --- touches ----------------------------------------------------------------------------------
/** Region coordinates of a point: (0, 0) bottom-left, (1, 1) top-right. */
function regionPos(rect, clientX, clientY) {
  return [(clientX - rect.left) / rect.width, 1 - (clientY - rect.top) / rect.height];
}

function onRegionTouch(event) {
  event.preventDefault();
  const at = inputTime(event.timeStamp);
  inputs.lastTouchMs = at;
  // The inputs for the times the page missed go out first: up to a landing or a lift as the
  // fingers were before it; up to a move on the fingers' slide to where it went (sendInput).
  if (event.type !== 'touchmove') fillInputs(Math.min(at, client.input_known_until_ms(at)));
  const rect = dom.region.getBoundingClientRect();
  for (const touch of event.changedTouches) {
    const [x, y] = regionPos(rect, touch.clientX, touch.clientY);
    if (event.type === 'touchstart') {
      client.touch_down(touch.identifier, x, y, at);
      guide.landed();
    }
    else if (event.type === 'touchmove') client.touch_move(touch.identifier, x, y, at);
    else client.touch_up(touch.identifier);
  }
  sendInput(at);
}

const stick = { id: null };
function joystickAt(clientX, clientY) {
  const rect = dom.joystick.getBoundingClientRect();
  const radius = rect.width / 2;
  let dx = (clientX - rect.left - radius) / radius;
  let dy = -(clientY - rect.top - radius) / radius;
  const length = Math.hypot(dx, dy);
  if (length > 1) { dx /= length; dy /= length; }
  client.set_joystick(dx, dy);
  dom.knob.style.transform = `translate(${dx * radius * 0.7}px, ${-dy * radius * 0.7}px)`;
}
function joystickRelease() {
  stick.id = null;
  client.set_joystick(0, 0);
  dom.knob.style.transform = '';
}
function onJoystickTouch(event) {
  event.preventDefault();
  for (const touch of event.changedTouches) {
    if (event.type === 'touchstart' && stick.id === null) stick.id = touch.identifier;
    if (touch.identifier !== stick.id) continue;
    if (event.type === 'touchend' || event.type === 'touchcancel') joystickRelease();
    else joystickAt(touch.clientX, touch.clientY);
  }
  sendInput();
}

// The joystick condition's movement stick, in the region's place: its deflection (unit disk, x
// right, y up = the avatar's front) is the velocity asked for.
const moveStick = { id: null };
function moveStickAt(clientX, clientY) {
  const rect = dom.moveStick.getBoundingClientRect();
  const radius = rect.width / 2;
  let dx = (clientX - rect.left - radius) / radius;
  let dy = -(clientY - rect.top - radius) / radius;
  const length = Math.hypot(dx, dy);
  if (length > 1) { dx /= length; dy /= length; }
  client.set_move_stick(dx, dy);
  dom.moveKnob.style.transform = `translate(${dx * radius * 0.7}px, ${-dy * radius * 0.7}px)`;
}
function moveStickRelease() {
  moveStick.id = null;
  client.set_move_stick(0, 0);
  dom.moveKnob.style.transform = '';
}
function onMoveStickTouch(event) {
  event.preventDefault();
  for (const touch of event.changedTouches) {
    if (event.type === 'touchstart' && moveStick.id === null) {
      moveStick.id = touch.identifier;
      guide.landed();
    }
    if (touch.identifier !== moveStick.id) continue;
    if (event.type === 'touchend' || event.type === 'touchcancel') moveStickRelease();
    else moveStickAt(touch.clientX, touch.clientY);
  }
  sendInput();
}

for (const type of ['touchstart', 'touchmove', 'touchend', 'touchcancel']) {
  dom.region.addEventListener(type, onRegionTouch, { passive: false });
  dom.joystick.addEventListener(type, onJoystickTouch, { passive: false });
  dom.moveStick.addEventListener(type, onMoveStickTouch, { passive: false });
}
// No page scroll, pinch zoom or Safari's gesture zoom anywhere outside the settings.
document.addEventListener('touchmove', (e) => { if (!e.target.closest('#settings, #calibration')) e.preventDefault(); }, { passive: false });
document.addEventListener('gesturestart', (e) => e.preventDefault());
document.addEventListener('contextmenu', (e) => e.preventDefault());
document.addEventListener('dblclick', (e) => e.preventDefault());

// A mouse works too (one foot at a time), for trying the client on a desktop.
const MOUSE_ID = 0x7fffffff;
function bindMouse(element, down, move, up) {
  element.addEventListener('pointerdown', (e) => {
    if (e.pointerType !== 'mouse') return;
    element.setPointerCapture(e.pointerId);
    down(e);
  });
  element.addEventListener('pointermove', (e) => { if (e.pointerType === 'mouse' && e.buttons) move(e); });
  element.addEventListener('pointerup', (e) => { if (e.pointerType === 'mouse') up(e); });
}
bindMouse(dom.region,
  (e) => client.touch_down(MOUSE_ID, ...regionPos(dom.region.getBoundingClientRect(), e.clientX, e.clientY), inputTime(e.timeStamp)),
  (e) => client.touch_move(MOUSE_ID, ...regionPos(dom.region.getBoundingClientRect(), e.clientX, e.clientY), inputTime(e.timeStamp)),
  () => client.touch_up(MOUSE_ID));
bindMouse(dom.joystick, (e) => joystickAt(e.clientX, e.clientY), (e) => joystickAt(e.clientX, e.clientY), joystickRelease);
bindMouse(dom.moveStick, (e) => moveStickAt(e.clientX, e.clientY), (e) => moveStickAt(e.clientX, e.clientY), moveStickRelease);

// Leaving the page lifts every finger.
addEventListener('blur', () => { client.cancel_touches(); joystickRelease(); moveStickRelease(); });

document.getElementById('fullscreen').addEventListener('click', async () => {
  const root = document.documentElement;
  const request = root.requestFullscreen ?? root.webkitRequestFullscreen;
  if (!request) return;
  try {
    await request.call(root);
    await screen.orientation?.lock?.('landscape');
  } catch {
    // Fullscreen or the orientation lock is not offered here (e.g. iPad Safari's lock).
  }
});

// --- keeping the session on screen ---------------------------------------------------------------
// The screen stays awake while connected (Screen Wake Lock; re-taken when the page is shown again).
const wake = { lock: null, state: 'navigator' in globalThis && 'wakeLock' in navigator ? 'released' : 'unsupported' };
async function updateWakeLock() {
  if (wake.state === 'unsupported') return;
  const want = link.state === 'connected' && document.visibilityState === 'visible';
  if (want && !wake.lock) {
    wake.lock = 'pending';
    try {
      wake.lock = await navigator.wakeLock.request('screen');
      wake.state = 'held';
      wake.lock.addEventListener('release', () => { wake.lock = null; wake.state = 'released'; });
    } catch (error) {
      wake.lock = null;
      wake.state = `refused: ${error.name}`;
    }
  } else if (!want && wake.lock && wake.lock !== 'pending') {
    wake.lock.release();
  }
}
document.addEventListener('visibilitychange', updateWakeLock);
// A back swipe or the back button would leave the session: the page keeps one history entry to
// fall back on, and going back opens the settings instead.
history.pushState({ touchwalker: true }, '');
addEventListener('popstate', () => {
  history.pushState({ touchwalker: true }, '');
  document.getElementById('open-settings').click();
});
document.addEventListener('selectstart', (e) => { if (!e.target.closest?.('#settings input')) e.preventDefault(); });

// --- finger markers ---------------------------------------------------------------------------
const markers = [];
function drawMarkers() {
  const m = client.finger_markers();
  const count = m.length / 3;
  while (markers.length < count) {
    const el = document.createElement('div');
    dom.region.appendChild(el);
    markers.push(el);
  }
  markers.forEach((el, i) => {
    const hidden = i >= count;
    if (el.hidden !== hidden) el.hidden = hidden;
    if (hidden) return;
    // Only what changed is written: a new text node every frame would churn the DOM.
    const foot = m[i * 3 + 2];
    if (el.dataset.foot !== String(foot)) {
      el.dataset.foot = String(foot);
      el.className = `finger ${foot === 0 ? 'left' : foot === 1 ? 'right' : 'none'}`;
      el.textContent = foot === 0 ? 'L' : foot === 1 ? 'R' : '';
    }
    el.style.left = `${m[i * 3] * 100}%`;
    el.style.top = `${(1 - m[i * 3 + 1]) * 100}%`;
  });
}

// --- input ---------------------------------------------------------------------------------
/**
 * Sends the input for time `at` (default now): right after every touch change, and on a timer in
 * between (the server applies the inputs at the times they carry; the timer keeps latency
 * measured, and lets a lifted hand turn into standing). A slow or busy page runs its timer late
 * (5–8 Hz under CPU throttling): the inputs for the times it missed, one per interval, go out
 * first, with each finger where its slide put it then (pacing.rs), so the server's playout
 * applies a steady walk rather than a foot that stands and jumps. Independent of the display rate.
 */
const inputs = { lastMs: -Infinity, lastTouchMs: -Infinity, timerMs: -Infinity };
/** The most of a late timer's gap that is filled in (ms); an older gap is left as it was. */
const MAX_FILL_MS = 250;
/** A timer this late (ms) woke a page that was busy: touch events may be queued behind it. */
const LATE_TIMER_MS = 2 * INPUT_INTERVAL_MS;
/** An input time for an event stamped `stamp`: never before the last input sent. */
function inputTime(stamp) {
  return Math.max(Number.isFinite(stamp) && stamp > 0 ? stamp : performance.now(), inputs.lastMs);
}
/** Sends the inputs for the interval times missed before `at`. */
function fillInputs(at) {
  if (!link.socket || link.socket.readyState !== WebSocket.OPEN) return;
  const first = Math.max(inputs.lastMs + INPUT_INTERVAL_MS, at - MAX_FILL_MS);
  for (let t = first; t <= at - INPUT_INTERVAL_MS / 2; t += INPUT_INTERVAL_MS) {
    link.send(client.input_frame(t), t);
    inputs.lastMs = t;
  }
}
/**
 * Sends the inputs up to `at`, or up to the time every finger is known (a landing waits for its
 * slide); a touch change (`changed`) goes out even at the time of the last input sent.
 */
function sendInput(at = performance.now(), changed = true) {
  if (!link.socket || link.socket.readyState !== WebSocket.OPEN) return false;
  const upTo = Math.min(at, client.input_known_until_ms(at));
  if (upTo < inputs.lastMs || (upTo === inputs.lastMs && !changed)) return false;
  fillInputs(upTo);
  const frame = client.input_frame(upTo);
  link.send(frame, upTo);
  inputs.lastMs = upTo;
  return Boolean(frame);
}
/**
 * The timer's inputs. A page that woke late (it was busy) may have touch events queued behind the
 * timer: it sends only what it knows, up to its last touch event or its previous wake-up, and the
 * events that follow fill in the rest on the fingers' slides (at one gap's delay when none come).
 */
function onInputTimer() {
  const now = performance.now();
  const gapMs = now - inputs.timerMs;
  inputs.timerMs = now;
  sendInput(gapMs <= LATE_TIMER_MS ? now : Math.max(inputs.lastTouchMs, now - gapMs), false);
}
setInterval(onInputTimer, INPUT_INTERVAL_MS);
/**
 * Just in time: beside the timer, one input a lead before the deadline the newest pose names
 * (`next_input_by_ms`, docs/protocol.md), so the fingers as they are then make the next tick and
 * wait least for it; replanned at every pose.
 */
const jit = { timer: 0, atMs: NaN, enabled: true };
/** Input-to-pose latencies of the newest poses (ms), for the benchmarks. */
const latencies = [];
function planJustInTime() {
  const at = client.just_in_time_ms();
  // A send already planned no later goes first (replanning it at every pose could put it off for good).
  if (!jit.enabled || !Number.isFinite(at) || (jit.timer && jit.atMs <= at)) return;
  clearTimeout(jit.timer);
  jit.atMs = at;
  jit.timer = setTimeout(() => {
    jit.timer = 0;
    const now = performance.now();
    if (sendInput(now, false)) client.just_in_time_sent(now);
  }, Math.max(0, at - performance.now()));
}

// --- the display loop ---------------------------------------------------------------------------
const fps = { frames: 0, since: performance.now(), value: 0 };
/** The page's own work per drawn frame (ms), for the frame-budget benchmark: a ring of recent frames. */
const work = { ms: new Float32Array(1024), count: 0 };
/** The shortest time between drawn frames (ms); 0 draws at the display's rate (test hook). */
const drawing = { minIntervalMs: 0, lastMs: -Infinity };
function frame(now) {
  if (now - drawing.lastMs < drawing.minIntervalMs) {
    requestAnimationFrame(frame);
    return;
  }
  drawing.lastMs = now;
  const started = performance.now();
  client.advance(now);
  if (client.has_pose()) {
    view.update(client.joint_positions(), client.joint_rotations(), client.avatar_frame(), client.contacts());
    if (guide.shown) guide.moved(client.avatar_frame());
  }
  // The top-down view is drawn into the region, which the joystick condition hides.
  tasks.frame();
  view.render(settings.condition === 'joystick' ? null : dom.region.getBoundingClientRect());
  drawMarkers();
  work.ms[work.count % work.ms.length] = performance.now() - started;
  work.count += 1;

  fps.frames += 1;
  if (now - fps.since >= 500) {
    fps.value = (fps.frames * 1000) / (now - fps.since);
    fps.frames = 0;
    fps.since = now;
    view.adaptResolution(fps.value);
    if (settings.experimenter) {
      dom.fps.textContent = `${fps.value.toFixed(0)} fps`;
      dom.latency.textContent = link.latencyMs === null ? '– ms' : `${link.latencyMs.toFixed(0)} ms`;
      dom.tick.textContent = client.has_pose() ? `tick ${client.tick()}` : '';
    }
    showInstruction();
  }
  requestAnimationFrame(frame);
}

// --- the test hook ------------------------------------------------------------------------------
window.touchwalker = {
  /**
   * Draws at most `fps` frames a second (0: the display's rate). For tests in a software-rendered
   * headless browser, where drawing at full rate starves the page's timers of the main thread.
   */
  limitDrawing(fps) {
    drawing.minIntervalMs = fps > 0 ? 1000 / fps : 0;
  },
  /** What the page shows now: connection, latest pose and the drawn feet. */
  state() {
    return {
      ...JSON.parse(client.state_json()),
      connected: link.state === 'connected' && link.socket?.readyState === WebSocket.OPEN,
      connection: link.state,
      message: link.message,
      session_id: link.sessionId,
      resumes: link.resumes,
      new_sessions: link.newSessions,
      notice: link.notice,
      banner: dom.banner.hidden ? '' : dom.bannerText.textContent,
      instruction: dom.instruction.textContent,
      guide: guide.shown,
      region_px: layoutNow.regionPx,
      region_cm: layoutNow.regionPx / cssPxPerCm(settings),
      region_clamped: layoutNow.clamped,
      calibrated: settings.devicePxPerCm > 0,
      wake_lock: wake.state,
      camera_lag_rad: view.cameraLagRad(client.avatar_frame()[3]),
      foot_marks: view.marks.count,
      fps: fps.value,
      latency_ms: link.latencyMs,
    };
  },
  /** Rectangles of the visible controls (CSS px): region, sticks, buttons, top bar parts, banner. */
  controls: controlRects,
  /**
   * The page's own work per drawn frame over the last `n` frames (ms: wasm advance, three.js
   * scene update and draw calls, markers) and the wasm memory size, for the frame-budget benchmark.
   */
  frameWork(n = 600) {
    const k = Math.min(n, work.count, work.ms.length);
    const recent = [];
    for (let i = 1; i <= k; i++) recent.push(work.ms[(work.count - i) % work.ms.length]);
    recent.sort((a, b) => a - b);
    const at = (q) => (recent.length ? recent[Math.min(recent.length - 1, Math.floor(q * recent.length))] : null);
    return {
      frames: work.count, sampled: k, mean_ms: k ? recent.reduce((a, b) => a + b, 0) / k : null,
      p50_ms: at(0.5), p95_ms: at(0.95), max_ms: k ? recent[k - 1] : null, wasm_bytes: wasm.memory.buffer.byteLength,
    };
  },
  /**
   * Input-to-pose latencies (ms) of the inputs applied since the last call, and the just-in-time
   * sends' `[made, missed, lead_ms]`; `justInTime(false)` leaves the timer alone (benchmarks).
   */
  latencies() {
    return { latencies_ms: latencies.splice(0), just_in_time: client.just_in_time_figures() };
  },
  justInTime(enabled) {
    jit.enabled = enabled;
    clearTimeout(jit.timer);
    jit.timer = 0;
    jit.atMs = NaN;
  },
  /** The study task's state, and its controls for tests. */
  tasks,
  /** A study participant's steps (null outside a study). */
  study,
};

// A study's page opens a session only for a tutorial or task step.
if (!study || study.motionStep()) link.connect();
showConnection();
requestAnimationFrame(frame);
