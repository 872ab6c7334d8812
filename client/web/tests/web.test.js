// The web client in headless Chromium against the real server and the shipped model: the page
// at / shows the avatar and the touch region; real touches (Chromium's touch pipeline, via the
// DevTools protocol) put two feet and the joystick thumb down at once; two fingers walking in the
// region move the avatar forward, lateral strokes move it sideways, a thumb on the joystick turns
// it (while two fingers walk), and a dropped connection shows "reconnecting" and resumes the same
// session. Screenshots go to build/test-artifacts/web/.
//
// The walks are driven from inside the page, as TouchEvents on the region and the joystick at
// 60 Hz: Chromium hands DevTools touch moves to the page once per rendered frame, and software
// rendering here manages ~25 frames a second, too coarse for the model (it needs the fingers
// sampled at the 30 Hz tick rate, as a tablet's 60-120 Hz touch events are).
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
const strokes = {
  // From ahead of the avatar to behind it: the body walks forward (1.1 m/s).
  forward: { gait: { periodMs: 1000, stance: 0.6 }, at: (s, foot) => ({ x: foot === 0 ? 0.45 : 0.55, y: 0.67 - 0.34 * s }) },
  // Side steps as the bot's `side` gait makes them (0.4 m/s): each finger strokes from the
  // avatar's left toward its right, on its own side of the centre line; the body steps left.
  lateral: { gait: { periodMs: 1250, stance: 0.55 }, at: (s, foot) => ({ x: (foot === 0 ? 0.34 : 0.52) + 0.14 * s, y: 0.5 }) },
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
 * disc): touch events dispatched in the page at 60 Hz to the region and the joystick, with
 * finger positions from the gait. Returns `end`, the page's state as the last stroke ends
 * (before the lifted fingers' flight and the avatar's stop), and `turned`, the heading turned
 * meanwhile (rad, positive left), unwrapped from samples taken beside the walk (the avatar turns
 * at most ~2.7 rad/s, far below half the sampling rate).
 */
async function walk(browser, { durationMs, stroke, joystick = null }) {
  // Software rendering takes most of the main thread here, leaving the touch timer ~11 Hz; a
  // tablet's touch events come at 60-120 Hz. Drawing less often during the walk gives the timer
  // its 60 Hz (the screenshots are taken after, at the full rate).
  await browser.page.evaluate(() => window.touchwalker.limitDrawing(8));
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
  const { gait, at } = strokes[stroke];
  const spec = { durationMs, joystick, gait, stroke: at.toString(), ids: [LEFT_FINGER, RIGHT_FINGER, THUMB] };
  await browser.page.evaluate((spec) => new Promise((resolve) => {
    const stroke = new Function(`return (${spec.stroke})`)();
    const region = document.getElementById('region');
    const stick = document.getElementById('joystick');
    const [leftId, rightId, thumbId] = spec.ids;
    let down = new Map(); // id -> Touch
    const started = performance.now();
    const timer = setInterval(() => {
      const now = performance.now() - started;
      const r = region.getBoundingClientRect();
      const next = new Map();
      if (now < spec.durationMs) {
        [leftId, rightId].forEach((id, foot) => {
          const phase = ((now / spec.gait.periodMs) + foot * 0.5) % 1;
          if (phase >= spec.gait.stance) return;
          const p = stroke(phase / spec.gait.stance, foot);
          next.set(id, new Touch({ identifier: id, target: region, clientX: r.left + p.x * r.width, clientY: r.top + (1 - p.y) * r.height }));
        });
        if (spec.joystick) {
          const j = stick.getBoundingClientRect();
          const radius = j.width / 2;
          next.set(thumbId, new Touch({
            identifier: thumbId, target: stick,
            clientX: j.left + radius + spec.joystick.x * radius * 0.9,
            clientY: j.top + radius - spec.joystick.y * radius * 0.9,
          }));
        }
      }
      down = window.testTouches.change(down, next);
      if (now >= spec.durationMs) {
        clearInterval(timer);
        resolve();
      }
    }, 16);
  }), spec);
  const end = await state(browser.page);
  await sleep(300);
  walking = false;
  const turned = await sampler;
  await browser.page.evaluate(() => window.touchwalker.limitDrawing(0));
  return { turned, end };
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
    assert.match(await page.textContent('#hud-connection'), /connected/i);
    await screenshot(page, '1-opened');
    assert.deepEqual(browser.errors, []);
  });

  it('real touches put two feet and the joystick thumb down at once', async () => {
    const { page, touch } = browser;
    const { region, joystick } = await layout(page);
    const at = (rect, x, y) => ({ x: rect.left + x * rect.width, y: rect.top + (1 - y) * rect.height });
    // The fingers lift whatever happens, so a failure here leaves the next tests a standing avatar.
    try {
      // Left finger ahead-left, right finger behind-right, thumb pushed left on the joystick.
      await touch.set(new Map([[LEFT_FINGER, at(region, 0.4, 0.6)]]));
      await touch.set(new Map([[LEFT_FINGER, at(region, 0.4, 0.6)], [RIGHT_FINGER, at(region, 0.6, 0.4)]]));
      await touch.set(new Map([[LEFT_FINGER, at(region, 0.4, 0.6)], [RIGHT_FINGER, at(region, 0.6, 0.4)], [THUMB, at(joystick, 0.1, 0.5)]]));
      await touch.set(new Map([[LEFT_FINGER, at(region, 0.4, 0.5)], [RIGHT_FINGER, at(region, 0.6, 0.3)], [THUMB, at(joystick, 0.1, 0.5)]]));
      const input = await waitFor(page, () => {
        const i = window.touchwalker.state().input;
        return i && i.left && i.right && i.turn_rad && i.left[1] < 0.05 && i.right[1] < -0.3 ? i : null;
      }, 'both feet and a turn in the input');
      // Region (0.4, 0.5) is 0.2 m left of the avatar (+x) level with it; (0.6, 0.3) 0.2 m right, 0.4 m behind.
      assert.ok(Math.abs(input.left[0] - 0.2) < 0.02 && Math.abs(input.left[1]) < 0.02, `left foot ${input.left}`);
      assert.ok(Math.abs(input.right[0] + 0.2) < 0.02 && Math.abs(input.right[1] + 0.4) < 0.02, `right foot ${input.right}`);
      assert.ok(input.turn_rad > 0, `pushed left turns left: ${input.turn_rad}`);
      assert.equal(await page.locator('#region .finger:not([hidden])').count(), 2, 'two finger markers');
      await screenshot(page, '2-touches');
      // The thumb lifts first, then the right finger, then the left: the feet swing in turn.
      await touch.set(new Map([[LEFT_FINGER, at(region, 0.4, 0.5)], [RIGHT_FINGER, at(region, 0.6, 0.3)]]));
      await touch.set(new Map([[LEFT_FINGER, at(region, 0.4, 0.5)]]));
      await waitFor(page, () => {
        const i = window.touchwalker.state().input;
        return i.left && i.right === null && i.turn_rad === null;
      }, 'the right foot to swing and the turn to stop');
    } finally {
      await touch.release();
    }
  });

  it('two fingers walking in the region move the avatar forward at least 1 m', async () => {
    const start = await settle(browser.page);
    const { end } = await walk(browser, { durationMs: 5000, stroke: 'forward' });
    const d = moved(start, end);
    assert.ok(end.tick > start.tick + 100, `the session stepped: ticks ${start.tick} -> ${end.tick}`);
    assert.ok(d.forward >= 1.0, `forward ${d.forward.toFixed(2)} m (left ${d.left.toFixed(2)} m)`);
    assert.ok(Math.abs(d.left) < d.forward / 2, `mostly straight: ${JSON.stringify(d)}`);
    await screenshot(browser.page, '3-walked-forward');
  });

  it('lateral strokes move the avatar sideways', async () => {
    const start = await settle(browser.page);
    const { end } = await walk(browser, { durationMs: 4000, stroke: 'lateral' });
    const d = moved(start, end);
    // The strokes ask for 0.4 m/s to the left. The avatar also drifts forward here, ~1 m in 4 s
    // (the bot's same side gait drifts 0.4 m in 5 s): hence the loose second bound.
    assert.ok(d.left >= 0.8, `to the left ${d.left.toFixed(2)} m (forward ${d.forward.toFixed(2)} m)`);
    assert.ok(d.left > 0.5 * Math.abs(d.forward), `mostly sideways: ${JSON.stringify(d)}`);
    await screenshot(browser.page, '4-walked-sideways');
  });

  it('a thumb on the joystick turns the avatar while two fingers walk', async () => {
    await settle(browser.page);
    const { turned } = await walk(browser, { durationMs: 2500, stroke: 'forward', joystick: { x: -0.9, y: 0.3 } });
    assert.ok(turned >= 0.8, `turned left by ${turned.toFixed(2)} rad`);
    const { turned: back } = await walk(browser, { durationMs: 2500, stroke: 'forward', joystick: { x: 0.9, y: 0.3 } });
    assert.ok(back <= -0.8, `and right by ${(-back).toFixed(2)} rad`);
    await screenshot(browser.page, '5-turned');
  });

  it('a dropped connection shows reconnecting and the session resumes when it is back', async () => {
    const { page } = browser;
    const before = await state(page);
    proxy.cut();
    await waitFor(page, () => window.touchwalker.state().connection === 'reconnecting', 'the reconnecting state');
    assert.equal(await page.isVisible('#banner'), true);
    assert.match(await page.textContent('#banner'), /reconnecting/i);
    await screenshot(page, '6-reconnecting');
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
    // Only the short "reconnected" notice may still show.
    assert.ok(!(await page.isVisible('#banner')) || /reconnected/i.test(await page.textContent('#banner')));
    await screenshot(page, '7-resumed');
  });
});
