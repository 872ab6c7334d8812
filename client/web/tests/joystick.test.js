// The virtual-joystick (VJ) layout in headless Chromium against the real server, the shipped
// model and the shipped clips: `?condition=joystick` opens a joystick session with the movement
// stick where the touch region is (dominant-hand side) and the facing stick unchanged; real
// touches (Chromium's touch pipeline, via the DevTools protocol) on the movement stick walk the
// avatar forward, a second thumb on the facing stick at the same time turns it, and releasing the
// stick stops it. The settings switch the tablet back to TouchWalker. Screenshots go to
// build/test-artifacts/web/.
import assert from 'node:assert/strict';
import { after, before, describe, it } from 'node:test';
import { screenshot, sleep, startBrowser, startServer, waitFor } from './harness.js';

const MOVE_THUMB = 11;
const FACING_THUMB = 12;

const state = (page) => page.evaluate(() => window.touchwalker.state());

async function layout(page) {
  return page.evaluate(() => {
    const rect = (id) => {
      const el = document.getElementById(id);
      const r = el.getBoundingClientRect();
      return { left: r.left, top: r.top, width: r.width, height: r.height, visible: el.checkVisibility() };
    };
    return { region: rect('region'), move: rect('move-stick'), facing: rect('joystick') };
  });
}

/** A point on a round stick at deflection (x right, y up) in the unit disk. */
function onStick(rect, x, y) {
  const radius = rect.width / 2;
  return { x: rect.left + radius + x * radius, y: rect.top + radius - y * radius };
}

/** The avatar's displacement since `from`, in `from`'s avatar frame: {forward, left}. */
function moved(from, to) {
  const dx = to.root[0] - from.root[0];
  const dz = to.root[2] - from.root[2];
  const h = from.heading;
  return { forward: dx * Math.sin(h) + dz * Math.cos(h), left: dx * Math.cos(h) - dz * Math.sin(h) };
}

describe('the virtual-joystick layout in Chromium', () => {
  let server;
  let browser;
  let url;

  before(async () => {
    server = await startServer();
    browser = await startBrowser();
    url = `http://${server.host}:${server.port}/`;
    await browser.page.goto(`${url}?condition=joystick`);
  });

  after(async () => {
    await browser?.close();
    await server?.stop();
  });

  it('?condition=joystick opens a joystick session with the movement stick in the region\'s place', async () => {
    const { page } = browser;
    await waitFor(page, () => window.touchwalker?.state().connected, 'the joystick session to open');
    const s = await state(page);
    assert.equal(s.condition, 'joystick');
    assert.ok(s.root[1] > 0.5, `the avatar stands: ${s.root}`);
    const { region, move, facing } = await layout(page);
    assert.equal(region.visible, false, 'no touch region in the joystick condition');
    assert.equal(move.visible, true, 'the movement stick is shown');
    assert.ok(move.left > facing.left + facing.width, 'right-handed: the movement stick on the right, the facing stick on the left');
    await screenshot(page, 'vj-1-opened');
    assert.deepEqual(browser.errors, []);
  });

  it('real touches on the movement stick walk forward, a second thumb turns, and the release stops', async () => {
    const { page, touch } = browser;
    const { move, facing } = await layout(page);
    const start = await state(page);
    await page.evaluate(() => window.touchwalker.limitDrawing(8));
    await touch.set(new Map([[MOVE_THUMB, onStick(move, 0, 0.5)]]));
    const input = await waitFor(page, () => {
      const i = window.touchwalker.state().input;
      return i?.stick && i.stick[1] > 0.4 ? i : null;
    }, 'the stick in the input');
    assert.ok(Math.abs(input.stick[0]) < 0.05 && Math.abs(input.stick[1] - 0.5) < 0.05, `stick ${input.stick}`);
    assert.equal(input.left, null, 'no feet in a joystick input');
    await sleep(3000);
    const walked = await state(page);
    const d = moved(start, walked);
    assert.ok(d.forward > 1.5, `half deflection for 3 s walks forward ${d.forward.toFixed(2)} m (left ${d.left.toFixed(2)})`);
    assert.ok(Math.abs(d.left) < 0.3 * d.forward, `straight: ${JSON.stringify(d)}`);
    await screenshot(page, 'vj-2-walking');

    // Both thumbs down at once: walking on, turning left.
    await touch.set(new Map([[MOVE_THUMB, onStick(move, 0, 0.5)], [FACING_THUMB, onStick(facing, -0.9, 0)]]));
    const turning = await waitFor(page, () => {
      const i = window.touchwalker.state().input;
      return i?.turn_rad > 0 && i.stick?.[1] > 0.4 ? i : null;
    }, 'a turn beside the stick');
    assert.ok(turning.turn_rad > 0, `pushed left turns left: ${turning.turn_rad}`);
    const before = await state(page);
    await sleep(600);
    // Full deflection turns ~2.7 rad/s: 0.6 s stays within half a turn, so the wrap is unambiguous.
    const h = (await state(page)).heading - before.heading;
    const turned = Math.atan2(Math.sin(h), Math.cos(h));
    assert.ok(turned > 0.5, `turned left by ${turned.toFixed(2)} rad in 0.6 s`);

    await touch.release();
    await waitFor(page, () => {
      const i = window.touchwalker.state().input;
      return i?.stick && i.stick[0] === 0 && i.stick[1] === 0 && i.turn_rad === null;
    }, 'the released stick in the input');
    await sleep(1200);
    const a = await state(page);
    await sleep(500);
    const b = await state(page);
    const drift = Math.hypot(b.root[0] - a.root[0], b.root[2] - a.root[2]);
    assert.ok(drift < 0.02, `standing a second after the release: ${drift.toFixed(3)} m in 0.5 s`);
    await page.evaluate(() => window.touchwalker.limitDrawing(0));
    await screenshot(page, 'vj-3-stopped');
    assert.deepEqual(browser.errors, []);
  });

  it('the settings switch the tablet back to TouchWalker in a new session', async () => {
    const { page } = browser;
    const before = await state(page);
    await page.click('#open-settings');
    await page.selectOption('#settings select[name=condition]', 'touchwalker');
    await page.click('#settings button[type=submit]');
    await waitFor(page, () => {
      const s = window.touchwalker.state();
      return s.connected && s.condition === 'touchwalker' ? s : null;
    }, 'a touchwalker session');
    const after = await state(page);
    assert.notEqual(after.session_id, before.session_id, 'a new session');
    const { region, move } = await layout(page);
    assert.equal(region.visible, true, 'the touch region is back');
    assert.equal(move.visible, false, 'the movement stick is gone');
    await screenshot(page, 'vj-4-touchwalker');
  });
});
