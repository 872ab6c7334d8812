// The page's glue: loads the wasm client core, owns the WebSocket (connect, drop, resume), feeds
// touches on the region (or, in the joystick condition, the movement stick) and the joystick to it, runs the display-rate loop (interpolated pose ->
// three.js), the HUD, and the test hook `window.touchwalker`.
import init, { WebClient } from './pkg/touchwalker_web.js';
import { View } from './view.js';
import { bindSettingsPanel, loadSettings, regionSidePx, socketUrl } from './settings.js';
import { Tasks } from './tasks.js';

const CLIENT_NAME = 'touchwalker-web 0.1';
/** Reconnect delays (ms), growing to the last one while the server stays away. */
const RECONNECT_DELAYS_MS = [250, 500, 1000, 2000];
/** A connection that has taken input but sent nothing back for this long is treated as dropped. */
const SILENCE_LIMIT_MS = 3000;
/** Inputs go out on every touch change and at least this often (ms). */
const INPUT_INTERVAL_MS = 25;

const settings = loadSettings();
const dom = {
  region: document.getElementById('region'),
  joystick: document.getElementById('joystick'),
  knob: document.querySelector('#joystick .knob'),
  moveStick: document.getElementById('move-stick'),
  moveKnob: document.querySelector('#move-stick .knob'),
  connection: document.getElementById('hud-connection'),
  fps: document.getElementById('hud-fps'),
  latency: document.getElementById('hud-latency'),
  tick: document.getElementById('hud-tick'),
  banner: document.getElementById('banner'),
};

await init();
let client = newClient();
const view = new View(document.getElementById('view'), client.region_ground_side_m());
view.setTerrain(client.terrain_xs(), client.terrain_zs(), client.terrain_heights());

// --- connection ---------------------------------------------------------------------------------
const link = {
  socket: null,
  state: 'connecting', // connecting | connected | reconnecting | ended
  attempts: 0,
  // When the oldest input not followed by any server message was sent (null: none waiting).
  unansweredSinceMs: null,
  timer: 0,
  message: '',
  sessionId: '',
  latencyMs: null,
  resumes: 0,
};

function newClient() {
  return new WebClient(CLIENT_NAME, settings.token, settings.participant, settings.session, settings.scale, settings.condition);
}

function setState(state, message = '') {
  link.state = state;
  link.message = message;
  dom.connection.textContent = state;
  dom.connection.className = `state-${state}`;
  dom.banner.hidden = state === 'connected' || (state === 'connecting' && !message);
  dom.banner.className = state === 'ended' ? 'error' : '';
  dom.banner.textContent = message;
}

function connect() {
  clearTimeout(link.timer);
  let url;
  try {
    url = socketUrl(settings);
  } catch {
    setState('ended', `The server address "${settings.server}" is not a valid address; fix it in the settings.`);
    return;
  }
  const socket = new WebSocket(url, ['touchwalker.msgpack']);
  socket.binaryType = 'arraybuffer';
  link.socket = socket;
  socket.onopen = () => {
    link.unansweredSinceMs = null;
    socket.send(client.hello_frame());
  };
  socket.onmessage = (event) => {
    if (socket !== link.socket) return;
    link.unansweredSinceMs = null;
    const data = typeof event.data === 'string' ? new TextEncoder().encode(event.data) : new Uint8Array(event.data);
    handle(JSON.parse(client.receive(data, performance.now())));
  };
  socket.onclose = (event) => {
    if (socket !== link.socket) return;
    link.socket = null;
    client.disconnected();
    client.cancel_touches();
    if (client.phase() === 'ended') {
      if (link.state !== 'ended') setState('ended', `The server closed the session (${event.code} ${event.reason}).`);
      return;
    }
    const delay = RECONNECT_DELAYS_MS[Math.min(link.attempts, RECONNECT_DELAYS_MS.length - 1)];
    link.attempts += 1;
    const what = link.sessionId ? 'Connection lost — reconnecting; the walk resumes where it stopped.' : `Cannot reach the server at ${url} — retrying.`;
    setState(link.sessionId ? 'reconnecting' : 'connecting', what);
    link.timer = setTimeout(connect, delay);
  };
}

function handle(message) {
  switch (message.kind) {
    case 'hello':
      link.attempts = 0;
      if (message.resumed) link.resumes += 1;
      link.sessionId = message.session_id;
      view.setSkeleton(message.names, message.parents, message.offsets);
      setState('connected');
      break;
    case 'pose':
      if (message.latency_ms !== null) {
        link.latencyMs = link.latencyMs === null ? message.latency_ms : 0.9 * link.latencyMs + 0.1 * message.latency_ms;
      }
      break;
    case 'event':
      if (message.fatal) {
        const hint = message.code === 'bad_token' ? ' Check the study token in the settings.' : '';
        setState('ended', `${message.message}.${hint}`);
      } else {
        console.warn(`server event ${message.code}: ${message.message}`);
      }
      break;
    case 'bye':
      setState('ended', `The server ended the session: ${message.reason}.`);
      break;
    case 'error':
      console.error(message.message);
      break;
  }
}

/** A new session (settings changed): say bye on the old one, then start afresh. */
function restartSession() {
  const old = link.socket;
  link.socket = null;
  if (old && old.readyState === WebSocket.OPEN) {
    old.send(client.bye_frame('settings changed'));
    old.close(1000, 'settings changed');
  }
  client.free();
  client = newClient();
  link.sessionId = '';
  link.attempts = 0;
  link.latencyMs = null;
  setState('connecting');
  connect();
}

// --- layout ---------------------------------------------------------------------------------
function applyLayout() {
  const joystickCondition = settings.condition === 'joystick';
  document.body.classList.toggle('condition-joystick', joystickCondition);
  dom.moveStick.hidden = !joystickCondition;
  dom.region.setAttribute('aria-hidden', String(joystickCondition));
  document.body.classList.toggle('left-handed', settings.hand === 'left');
  document.body.classList.toggle('right-handed', settings.hand !== 'left');
  dom.region.style.setProperty('--region-px', `${regionSidePx(settings)}px`);
  client.set_region_scale(settings.scale);
}
addEventListener('resize', applyLayout);
bindSettingsPanel(settings, { onLayout: applyLayout, onSession: restartSession });
applyLayout();

// The study tasks (tasks.js): picker, scenes, stage HUD; the rules run in the client core.
const tasks = new Tasks({
  client: () => client,
  view,
  send: (bytes) => link.socket?.readyState === WebSocket.OPEN && (link.socket.send(bytes), true),
  condition: () => settings.condition,
  setRegionScale: (scale) => { settings.scale = scale; applyLayout(); },
});

// --- touches ----------------------------------------------------------------------------------
/** Region coordinates of a point: (0, 0) bottom-left, (1, 1) top-right. */
function regionPos(rect, clientX, clientY) {
  return [(clientX - rect.left) / rect.width, 1 - (clientY - rect.top) / rect.height];
}

function onRegionTouch(event) {
  event.preventDefault();
  const rect = dom.region.getBoundingClientRect();
  for (const touch of event.changedTouches) {
    const [x, y] = regionPos(rect, touch.clientX, touch.clientY);
    if (event.type === 'touchstart') client.touch_down(touch.identifier, x, y);
    else if (event.type === 'touchmove') client.touch_move(touch.identifier, x, y);
    else client.touch_up(touch.identifier);
  }
  sendInput();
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
    if (event.type === 'touchstart' && moveStick.id === null) moveStick.id = touch.identifier;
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
  (e) => client.touch_down(MOUSE_ID, ...regionPos(dom.region.getBoundingClientRect(), e.clientX, e.clientY)),
  (e) => client.touch_move(MOUSE_ID, ...regionPos(dom.region.getBoundingClientRect(), e.clientX, e.clientY)),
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
    el.hidden = i >= count;
    if (el.hidden) return;
    const foot = m[i * 3 + 2];
    el.className = `finger ${foot === 0 ? 'left' : foot === 1 ? 'right' : 'none'}`;
    el.textContent = foot === 0 ? 'L' : foot === 1 ? 'R' : '';
    el.style.left = `${m[i * 3] * 100}%`;
    el.style.top = `${(1 - m[i * 3 + 1]) * 100}%`;
  });
}

// --- input ---------------------------------------------------------------------------------
/**
 * Sends this moment's input: right after every touch change, and on a timer in between (the
 * server applies the latest input each tick; the timer keeps latency measured, and lets a lifted
 * hand turn into standing). Independent of the display rate.
 */
function sendInput() {
  const socket = link.socket;
  if (!socket || socket.readyState !== WebSocket.OPEN) return;
  const now = performance.now();
  const input = client.input_frame(now);
  if (input) {
    socket.send(input);
    link.unansweredSinceMs ??= now;
  }
  if (link.unansweredSinceMs !== null && now - link.unansweredSinceMs > SILENCE_LIMIT_MS) socket.close(4000, 'no answer');
}
setInterval(sendInput, INPUT_INTERVAL_MS);

// --- the display loop ---------------------------------------------------------------------------
const fps = { frames: 0, since: performance.now(), value: 0 };
/** The shortest time between drawn frames (ms); 0 draws at the display's rate (test hook). */
const drawing = { minIntervalMs: 0, lastMs: -Infinity };
function frame(now) {
  if (now - drawing.lastMs < drawing.minIntervalMs) {
    requestAnimationFrame(frame);
    return;
  }
  drawing.lastMs = now;
  client.advance(now);
  if (client.has_pose()) {
    view.update(client.joint_positions(), client.avatar_frame(), client.contacts());
  }
  // The top-down view is drawn into the region, which the joystick condition hides.
  tasks.frame();
  view.render(settings.condition === 'joystick' ? null : dom.region.getBoundingClientRect());
  drawMarkers();

  fps.frames += 1;
  if (now - fps.since >= 500) {
    fps.value = (fps.frames * 1000) / (now - fps.since);
    fps.frames = 0;
    fps.since = now;
    view.adaptResolution(fps.value);
    dom.fps.textContent = `${fps.value.toFixed(0)} fps`;
    dom.latency.textContent = link.latencyMs === null ? '– ms' : `${link.latencyMs.toFixed(0)} ms`;
    dom.tick.textContent = client.has_pose() ? `tick ${client.tick()}` : '';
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
      fps: fps.value,
      latency_ms: link.latencyMs,
    };
  },
  /** The study task's state, and its controls for tests. */
  tasks,
};

setState('connecting');
connect();
requestAnimationFrame(frame);
