// Where the controls go on any screen a lab hands out (tablets and phones, landscape and
// portrait): the top bar (connection, instruction line, task slot, buttons) along the top inside
// the safe area, the touch region on the dominant hand's side and the facing stick on the other,
// both along the bottom, sized so that nothing overlaps the region. The region's size comes from
// the settings (physical cm from the calibration); where the screen cannot hold it, it shrinks and
// the state says so.
import { regionSidePx } from './settings.js';

/** Gap between controls and to the screen's edges (CSS px). */
const MARGIN_PX = 16;
/** The facing stick's largest and smallest diameter (CSS px). */
const STICK_MAX_PX = 180;
const STICK_MIN_PX = 96;

/** The safe-area insets (CSS px), read through a probe element. */
function safeInsets() {
  let probe = document.getElementById('safe-probe');
  if (!probe) {
    probe = document.createElement('div');
    probe.id = 'safe-probe';
    document.body.appendChild(probe);
  }
  const s = getComputedStyle(probe);
  return { top: parseFloat(s.paddingTop) || 0, right: parseFloat(s.paddingRight) || 0, bottom: parseFloat(s.paddingBottom) || 0, left: parseFloat(s.paddingLeft) || 0 };
}

/**
 * Lays the screen out; returns `{regionPx, wantedPx, stickPx, clamped, portrait}`.
 * `topBar` is the element whose bottom edge the controls stay below.
 */
export function fitLayout(settings, { topBar }) {
  const inset = safeInsets();
  const width = innerWidth - inset.left - inset.right;
  const portrait = innerHeight > innerWidth;
  document.body.classList.toggle('portrait', portrait);
  const root = document.documentElement.style;
  root.setProperty('--margin-px', `${MARGIN_PX}px`);
  const barBottom = topBar.getBoundingClientRect().bottom;
  root.setProperty('--task-top', `${Math.ceil(barBottom + 4)}px`);
  // A study task's panel (title, instruction, clock) takes room under the bar when it shows;
  // messages go below it.
  const task = document.getElementById('task-slot');
  const taskBottom = task?.checkVisibility() ? task.getBoundingClientRect().bottom : 0;
  root.setProperty('--banner-top', `${Math.ceil(Math.max(barBottom, taskBottom) + 8)}px`);
  const below = innerHeight - inset.bottom - Math.max(barBottom, taskBottom) - 2 * MARGIN_PX;
  const wantedPx = regionSidePx(settings);
  let regionPx;
  let stickPx;
  if (portrait) {
    // Region and stick side by side along the bottom; the 3D view above.
    regionPx = Math.min(wantedPx, width - 3 * MARGIN_PX - STICK_MIN_PX, below);
    stickPx = Math.min(STICK_MAX_PX, width - 3 * MARGIN_PX - regionPx, below);
  } else {
    regionPx = Math.min(wantedPx, below, width / 2 - 2 * MARGIN_PX);
    stickPx = Math.min(STICK_MAX_PX, below, width / 2 - 2 * MARGIN_PX);
  }
  regionPx = Math.max(60, Math.floor(regionPx));
  stickPx = Math.max(60, Math.floor(stickPx));
  root.setProperty('--region-px', `${regionPx}px`);
  root.setProperty('--stick-px', `${stickPx}px`);
  // Messages sit under the top bar, between the region and the stick in landscape.
  const bannerMax = portrait ? width - 2 * MARGIN_PX : width - 2 * (Math.max(regionPx, stickPx) + 2 * MARGIN_PX);
  root.setProperty('--banner-max-px', `${Math.max(160, Math.floor(bannerMax))}px`);
  return { regionPx, wantedPx, stickPx, clamped: regionPx < wantedPx - 1, portrait };
}

/** Rectangles of the visible controls, for the test hook and the overlap check. */
export function controlRects() {
  const out = {};
  for (const id of ['region', 'joystick', 'move-stick', 'open-settings', 'fullscreen', 'hud', 'instruction', 'task-slot', 'banner']) {
    const el = document.getElementById(id);
    if (!el || !el.checkVisibility()) continue;
    const r = el.getBoundingClientRect();
    if (r.width === 0 || r.height === 0) continue;
    out[id] = { left: r.left, top: r.top, right: r.right, bottom: r.bottom, width: r.width, height: r.height };
  }
  return out;
}
