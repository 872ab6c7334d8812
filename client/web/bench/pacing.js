// Benchmark (not in the test suite: the 10 % goal is not met yet; docs/web-client.md). The walk does not depend on how often the page gets touch events: the same 12 s forward finger
// walk (each finger strokes the region from ahead to behind as a function of the wall clock, the
// other half a period later) in headless Chromium against the real server and model, as touch
// events dispatched in the page (1) by a 16 ms timer on a page that draws one frame a second (a
// software-rendered frame holds the main thread for tens of ms, hundreds on a busy machine), so
// the timer comes as near 60 Hz as it can (the reference), (2) by the same timer with the page's
// CPU throttled 4x (DevTools Emulation.setCPUThrottlingRate) and drawing at full rate, so the
// timer fires at only a few Hz, and (3) at 8 Hz. The distances of (2) and (3) must be within 10 %
// of (1), and no half second of the walk's middle may stall (stop-and-go). The figures are
// printed; a walk whose page could not even keep a slow tablet's rate (4 Hz throttled, 6 Hz for
// the 8 Hz walk: a machine too busy for the comparison) is reported and not judged.
import assert from 'node:assert/strict';
import { after, before, describe, it } from 'node:test';
import { startBrowser, startServer, waitFor } from '../tests/harness.js';

const WALK_MS = 12_000;
/** The walk's middle, judged for stalls (ms from its start). */
const STEADY_FROM_MS = 3000;
const STEADY_TO_MS = 11_000;

/**
 * In the page: the walk, touches every `intervalMs`; resolves with the avatar's forward position
 * sampled on every timer tick `[[ms, z], ...]`.
 */
function walk([durationMs, intervalMs]) {
  return new Promise((resolve) => {
    const region = document.getElementById('region');
    let down = new Map();
    const samples = [];
    const fire = (type, changed, all) => region.dispatchEvent(new TouchEvent(type, {
      bubbles: true, cancelable: true, touches: all, targetTouches: all, changedTouches: changed,
    }));
    const started = performance.now();
    const tick = () => {
      const now = performance.now() - started;
      samples.push([now, window.touchwalker.state().root?.[2] ?? 0]);
      const r = region.getBoundingClientRect();
      const next = new Map();
      if (now < durationMs) {
        [1, 2].forEach((id, foot) => {
          const phase = ((now / 1000) + foot * 0.5) % 1;
          if (phase >= 0.6) return;
          const s = phase / 0.6;
          const p = { x: foot === 0 ? 0.45 : 0.55, y: 0.67 - 0.34 * s };
          // A finger that lands again is a new touch, as on a screen.
          const touchId = id + 10 * Math.floor((now / 1000) + foot * 0.5);
          next.set(touchId, new Touch({ identifier: touchId, target: region, clientX: r.left + p.x * r.width, clientY: r.top + (1 - p.y) * r.height }));
        });
      }
      const lifted = [...down.keys()].filter((id) => !next.has(id)).map((id) => down.get(id));
      const landed = [...next.keys()].filter((id) => !down.has(id)).map((id) => next.get(id));
      const moved = [...next.keys()].filter((id) => down.has(id)).map((id) => next.get(id));
      const remaining = [...down.values()].filter((t) => next.has(t.identifier));
      if (lifted.length) fire('touchend', lifted, remaining);
      if (moved.length) fire('touchmove', moved, moved);
      if (landed.length) fire('touchstart', landed, [...next.values()]);
      down = next;
      if (now >= durationMs + 1500) resolve(samples);
      else setTimeout(tick, intervalMs);
    };
    tick();
  });
}

/** Distance walked, the touch rate and the slowest half second of the walk's middle. */
function summary(samples) {
  const z = (ms) => {
    const i = samples.findIndex(([t]) => t >= ms);
    return i < 0 ? samples.at(-1)[1] : samples[i][1];
  };
  const during = samples.filter(([t]) => t <= WALK_MS);
  const rateHz = (during.length - 1) / (WALK_MS / 1000);
  const halves = [];
  for (let t = STEADY_FROM_MS; t + 500 <= STEADY_TO_MS; t += 500) halves.push((z(t + 500) - z(t)) / 0.5);
  return { distanceM: z(WALK_MS + 1500) - z(0), rateHz, slowestHalfSecond: Math.min(...halves), fastestHalfSecond: Math.max(...halves) };
}

describe('the walk does not depend on the touch-event rate', { timeout: 240_000 }, () => {
  let server;
  let browser;
  let url;
  let cdp;
  before(async () => {
    server = await startServer();
    browser = await startBrowser();
    url = `http://${server.host}:${server.port}/`;
    cdp = await browser.page.context().newCDPSession(browser.page);
  });
  after(async () => {
    await cdp?.send('Emulation.setCPUThrottlingRate', { rate: 1 }).catch(() => {});
    await browser?.close();
    await server?.stop();
  });

  async function walkOnce(label, { intervalMs, drawFps, throttle }) {
    const { page } = browser;
    await page.goto(url);
    await waitFor(page, () => window.touchwalker?.state().connected, 'the session to open');
    await page.evaluate((fps) => window.touchwalker.limitDrawing(fps), drawFps);
    if (throttle) await cdp.send('Emulation.setCPUThrottlingRate', { rate: throttle });
    let samples;
    try {
      samples = await page.evaluate(walk, [WALK_MS, intervalMs]);
    } finally {
      if (throttle) await cdp.send('Emulation.setCPUThrottlingRate', { rate: 1 });
    }
    const s = summary(samples);
    console.log(`# ${label}: ${s.distanceM.toFixed(2)} m in ${WALK_MS / 1000} s, touches at ${s.rateHz.toFixed(1)} Hz, half-second speeds ${s.slowestHalfSecond.toFixed(2)}–${s.fastestHalfSecond.toFixed(2)} m/s`);
    return s;
  }

  it('throttled 4x or touched at 8 Hz, the walk covers the distance of the 60 Hz one within 10 %, without stalls', async (t) => {
    const reference = await walkOnce('60 Hz touches', { intervalMs: 16, drawFps: 1 });
    assert.ok(reference.distanceM > 5, `the reference walk goes somewhere: ${reference.distanceM} m`);
    const throttled = await walkOnce('CPU throttled x4, drawing at full rate', { intervalMs: 16, drawFps: 0, throttle: 4 });
    const slow = await walkOnce('8 Hz touches', { intervalMs: 125, drawFps: 1 });
    let judged = 0;
    for (const [label, s, leastHz] of [['throttled x4', throttled, 4], ['8 Hz touches', slow, 6]]) {
      const ratio = s.distanceM / reference.distanceM;
      console.log(`# ${label}: ${(100 * ratio).toFixed(0)} % of the 60 Hz walk`);
      if (s.rateHz < leastHz) {
        // A machine so busy that the page ran its timer slower than a slow tablet's touches is
        // not the case this stands for; said, not judged.
        t.diagnostic(`${label}: the page ran its touch timer at ${s.rateHz.toFixed(1)} Hz (under ${leastHz} Hz): the machine is too busy to judge this walk`);
        continue;
      }
      judged += 1;
      assert.ok(Math.abs(ratio - 1) <= 0.1, `${label}: ${(100 * ratio).toFixed(0)} % of the 60 Hz walk's distance`);
      assert.ok(s.slowestHalfSecond > 0.35 * (reference.distanceM / (WALK_MS / 1000)),
        `${label}: a half second at ${s.slowestHalfSecond.toFixed(2)} m/s in the middle of the walk (stop-and-go)`);
    }
    if (!judged) t.skip('the page was too slow on this machine for either walk to be judged (see the diagnostics)');
    assert.deepEqual(browser.errors, []);
  });
});
