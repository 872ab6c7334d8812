// The web client in headless Chromium against the real server and the shipped model: the page
// at / shows the avatar and the touch region; two fingers walking in the region move the avatar
// forward, lateral strokes move it sideways, a thumb on the joystick turns it (while two fingers
// walk), and a dropped connection shows "reconnecting" and resumes the same session. Screenshots
// go to build/test-artifacts/web/.
import assert from 'node:assert/strict';
import { after, before, describe, it } from 'node:test';
import { screenshot, sleep, startBrowser, startProxy, startServer, waitFor } from './harness.js';

const LEFT_FINGER = 1;
const RIGHT_FINGER = 2;
const THUMB = 3;

/**
 * Finger walking as a person does it on the pad: each finger lands, slides one stroke while the
 * avatar's foot is planted, lifts, and the other finger does the same half a period later.
 * `stroke(s)` gives a finger's region position at stance progress s in [0, 1] for foot 0 or 1.
 */
const GAIT = { periodMs: 1000, stance: 0.6 };
const strokes = {
  // From ahead of the avatar to behind it: the body walks forward.
  forward: (s, foot) => ({ x: foot === 0 ? 0.45 : 0.55, y: 0.67 - 0.34 * s }),
  // Side steps: each finger strokes from the avatar's left toward its right, on its own side
  // of the centre line; the body steps left.
  lateral: (s, foot) => ({ x: (foot === 0 ? 0.35 : 0.47) + 0.13 * s, y: 0.5 }),
};

async function layout(page) {
  return page.evaluate(() => {
    const rect = (id) => {
      const r = document.getElementById(id).getBoundingClientRect();
      return { left: r.left, top: r.top, width: r.width, height: r.height };
    };
    return { region: rect('region'), joystick: rect('joystick') };
  });
}

/**
 * Walks for `durationMs` with `stroke`, optionally holding the joystick at `joystick` (unit
 * disc). Returns the heading turned meanwhile (rad, positive left), unwrapped from samples taken
 * beside the walk (the avatar turns at most ~2.7 rad/s, far below half the sampling rate).
 */
async function walk(browser, { durationMs, stroke, joystick = null }) {
  const { region, joystick: stick } = await layout(browser.page);
  let walking = true;
  const sampler = (async () => {
    let heading = (await state(browser.page)).heading;
    let turned = 0;
    while (walking) {
      await sleep(200);
      const h = (await state(browser.page)).heading;
      turned += Math.atan2(Math.sin(h - heading), Math.cos(h - heading));
      heading = h;
    }
    return turned;
  })();
  const started = Date.now();
  for (let now = 0; now < durationMs; now = Date.now() - started) {
    const points = new Map();
    [LEFT_FINGER, RIGHT_FINGER].forEach((id, foot) => {
      const phase = ((now / GAIT.periodMs) + foot * 0.5) % 1;
      if (phase >= GAIT.stance) return;
      const p = strokes[stroke](phase / GAIT.stance, foot);
      points.set(id, { x: region.left + p.x * region.width, y: region.top + (1 - p.y) * region.height });
    });
    if (joystick) {
      const r = stick.width / 2;
      points.set(THUMB, { x: stick.left + r + joystick.x * r * 0.9, y: stick.top + r - joystick.y * r * 0.9 });
    }
    await browser.touch.set(points);
    await sleep(Math.max(0, 16 - (Date.now() - started - now)));
  }
  await browser.touch.release();
  await sleep(300);
  walking = false;
  return sampler;
}

const state = (page) => page.evaluate(() => window.touchwalker.state());

/** Waits until the avatar stands (its root moves under 3 cm in 300 ms), so tests start at rest. */
async function settle(page) {
  let last = await state(page);
  for (let i = 0; i < 20; i++) {
    await sleep(300);
    const now = await state(page);
    if (Math.hypot(now.root[0] - last.root[0], now.root[2] - last.root[2]) < 0.03) return now;
    last = now;
  }
  throw new Error(`the avatar never came to rest: ${JSON.stringify(last)}`);
}

/** The avatar's displacement since `from`, in `from`'s avatar frame: {forward, left}. */
function moved(from, to) {
  const dx = to.root[0] - from.root[0];
  const dz = to.root[2] - from.root[2];
  const h = from.heading;
  return {
    forward: dx * Math.sin(h) + dz * Math.cos(h),
    left: dx * Math.cos(h) - dz * Math.sin(h),
  };
}

describe('the web client in Chromium', () => {
  let server;
  let proxy;
  let browser;

  before(async () => {
    server = await startServer();
    proxy = await startProxy(server);
    browser = await startBrowser();
    await browser.page.goto(proxy.url);
  });

  after(async () => {
    await browser?.close();
    await proxy?.close();
    await server?.stop();
  });

  it('opening / shows the avatar and the touch region', async () => {
    const { page } = browser;
    await waitFor(page, () => window.touchwalker?.state().connected, 'the session to open');
    const s = await state(page);
    assert.equal(s.tick, 0);
    assert.equal(s.feet.length, 2);
    for (const foot of s.feet) assert.equal(foot.position.length, 3, 'the feet are drawn');
    assert.ok(s.root[1] > 0.5, `the pelvis stands above the ground: ${s.root}`);
    const { region, joystick } = await layout(page);
    assert.ok(region.width > 100 && Math.abs(region.width - region.height) < 1, `a square region: ${JSON.stringify(region)}`);
    assert.ok(region.left > joystick.left, 'right-handed: the region is right of the joystick');
    assert.match(await page.textContent('#hud-connection'), /connected/);
    await screenshot(page, '1-opened');
    assert.deepEqual(browser.errors, []);
  });

  it('two fingers walking in the region move the avatar forward at least 1 m', async () => {
    const start = await settle(browser.page);
    await walk(browser, { durationMs: 5000, stroke: 'forward' });
    const end = await state(browser.page);
    const d = moved(start, end);
    assert.ok(end.tick > start.tick + 100, `the session stepped: ticks ${start.tick} -> ${end.tick}`);
    assert.ok(d.forward >= 1.0, `forward ${d.forward.toFixed(2)} m (left ${d.left.toFixed(2)} m)`);
    assert.ok(Math.abs(d.left) < d.forward / 2, `mostly straight: ${JSON.stringify(d)}`);
    await screenshot(browser.page, '2-walked-forward');
  });

  it('lateral strokes move the avatar sideways', async () => {
    const start = await settle(browser.page);
    await walk(browser, { durationMs: 4000, stroke: 'lateral' });
    const d = moved(start, await state(browser.page));
    assert.ok(d.left >= 0.3, `to the left ${d.left.toFixed(2)} m (forward ${d.forward.toFixed(2)} m)`);
    assert.ok(d.left > Math.abs(d.forward), `more sideways than forward: ${JSON.stringify(d)}`);
    await screenshot(browser.page, '3-walked-sideways');
  });

  it('a thumb on the joystick turns the avatar while two fingers walk', async () => {
    await settle(browser.page);
    const turned = await walk(browser, { durationMs: 2500, stroke: 'forward', joystick: { x: -0.9, y: 0.3 } });
    assert.ok(turned >= 0.8, `turned left by ${turned.toFixed(2)} rad`);
    const back = await walk(browser, { durationMs: 2500, stroke: 'forward', joystick: { x: 0.9, y: 0.3 } });
    assert.ok(back <= -0.8, `and right by ${(-back).toFixed(2)} rad`);
    await screenshot(browser.page, '4-turned');
  });

  it('a dropped connection shows reconnecting and the session resumes when it is back', async () => {
    const { page } = browser;
    const before = await state(page);
    proxy.cut();
    await waitFor(page, () => window.touchwalker.state().connection === 'reconnecting', 'the reconnecting state');
    assert.equal(await page.isVisible('#banner'), true);
    assert.match(await page.textContent('#banner'), /reconnecting/i);
    await screenshot(page, '5-reconnecting');
    await sleep(1500);
    proxy.restore();
    await waitFor(page, () => window.touchwalker.state().connected, 'the session to resume', 15_000);
    const resumed = await state(page);
    assert.equal(resumed.session_id, before.session_id, 'the same session');
    assert.equal(resumed.resumes, 1);
    assert.ok(resumed.tick >= before.tick, `the pose continues: tick ${before.tick} -> ${resumed.tick}`);
    await walk(browser, { durationMs: 2000, stroke: 'forward' });
    const walked = await state(page);
    assert.ok(walked.tick > resumed.tick + 30, `it walks on: tick ${resumed.tick} -> ${walked.tick}`);
    assert.ok(moved(resumed, walked).forward > 0.3, 'and moves forward again');
    assert.equal(await page.isVisible('#banner'), false);
    await screenshot(page, '6-resumed');
  });
});
