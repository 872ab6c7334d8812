// What a participant who has never seen the page meets, in headless Chromium against the real
// server and the shipped model, with real touches (Chromium's touch pipeline via the DevTools
// protocol): the first-run guide (fingertips walking in the region, a thumb on the stick, one
// instruction line) that goes once the fingers have taken a few steps, the participant's top bar
// (connection state only; the figures behind the experimenter setting), and turning with the
// thumb: the rate at half and full deflection (the documented curve: ≈26°/s and 90°/s), nothing
// after the release, and a camera that stays behind the avatar mid-turn. Screenshots go to
// build/test-artifacts/web/ (and docs/images/ with TOUCHWALKER_UPDATE_DOC_IMAGES=1).
import assert from 'node:assert/strict';
import { after, before, describe, it } from 'node:test';
import { docScreenshot, sleep, startBrowser, startServer, waitFor } from './harness.js';

const state = (page) => page.evaluate(() => window.touchwalker.state());
const rect = (page, id) => page.evaluate((id) => {
  const r = document.getElementById(id).getBoundingClientRect();
  return { left: r.left, top: r.top, width: r.width, height: r.height };
}, id);

/** The turn rates the facing stick's curve asks for (client/src/ui.rs: dead zone 0.15, then u(0.5 + 0.5u) of 90°/s). */
function askedRateRadPerSec(x) {
  const u = Math.min(1, (Math.abs(x) - 0.15) / 0.85);
  return u * (0.5 + 0.5 * u) * (Math.PI / 2);
}

describe('the first minute on a tablet', () => {
  let server;
  let browser;

  before(async () => {
    server = await startServer();
    browser = await startBrowser();
    await browser.page.goto(`http://${server.host}:${server.port}/`);
    await waitFor(browser.page, () => window.touchwalker?.state().connected, 'the session', 20_000);
  });

  after(async () => {
    await browser?.close();
    await server?.stop();
  });

  it('shows the guide and one instruction line, and the top bar shows the connection only', async () => {
    const { page } = browser;
    const s = await state(page);
    assert.equal(s.guide, true);
    assert.match(s.instruction, /two fingers/i);
    assert.equal(await page.isVisible('#region .guide-left'), true, 'a fingertip walks in the region');
    assert.equal(await page.isVisible('#region .guide-right'), true);
    assert.equal(await page.isVisible('#joystick .guide-thumb'), true, 'a thumb rocks on the stick');
    assert.equal(await page.textContent('#hud-connection'), 'Connected');
    assert.equal(await page.isVisible('#hud-figures'), false, 'no frame rate, latency or tick for the participant');
    await sleep(500);
    await docScreenshot(page, 'guide-first-run');
  });

  it('the guide goes after the first steps with real touches', async () => {
    const { page, touch } = browser;
    const r = await rect(page, 'region');
    const at = (x, y) => ({ x: r.left + x * r.width, y: r.top + (1 - y) * r.height });
    // Two fingers alternating: land ahead, slide back, lift.
    for (let i = 0; i < 2; i++) {
      for (const [id, x] of [[1, 0.42], [2, 0.58]]) {
        for (const y of [0.7, 0.6, 0.5, 0.4, 0.3]) await touch.set(new Map([[id, at(x, y)]]));
        await touch.release();
      }
    }
    const s = await waitFor(page, () => {
      const s = window.touchwalker.state();
      return s.guide ? null : s;
    }, 'the guide to go');
    assert.equal(await page.isVisible('#region .guide-left'), false);
    // The stance feet left prints on the ground (two at the start, one per landing since).
    const marks = await waitFor(page, () => window.touchwalker.state().foot_marks > 2 && window.touchwalker.state().foot_marks, 'foot marks');
    console.log(`foot marks after the first steps: ${marks}`);
    assert.doesNotMatch(s.instruction, /like legs/i, `a shorter line once walking: ${s.instruction}`);
    await docScreenshot(page, 'guide-gone');
    // The experimenter setting brings the figures back.
    await page.tap('#open-settings');
    await page.check('#settings input[name=experimenter]');
    await page.tap('#settings button[type=submit]');
    await waitFor(page, () => document.getElementById('hud-figures').checkVisibility(), 'the experimenter figures');
    assert.match(await page.textContent('#hud-figures'), /fps/);
    await page.tap('#open-settings');
    await page.uncheck('#settings input[name=experimenter]');
    await page.tap('#settings button[type=submit]');
  });

  it('the thumb turns at the documented rates, nothing after the release, the camera stays behind', async () => {
    const { page, touch } = browser;
    await page.evaluate(() => window.touchwalker.limitDrawing(8));
    const j = await rect(page, 'joystick');
    const centre = { x: j.left + j.width / 2, y: j.top + j.height / 2 };
    const results = [];
    for (const x of [0.5, 1.0]) {
      // Heading samples at 60 Hz in the page, and the moment the page sees the thumb lift.
      await page.evaluate(() => {
        const log = { samples: [], releasedMs: null, releasedHeading: null, lag: 0 };
        window.turnLog = log;
        log.timer = setInterval(() => {
          const s = window.touchwalker.state();
          log.samples.push([performance.now(), s.heading]);
          log.lag = Math.max(log.lag, Math.abs(s.camera_lag_rad));
        }, 16);
        document.getElementById('joystick').addEventListener('touchend', () => {
          log.releasedMs = performance.now();
          const s = window.touchwalker.state();
          log.releasedHeading = s.heading;
          log.latencyMs = s.latency_ms;
        }, { once: true, capture: true });
      });
      await touch.set(new Map([[3, { x: centre.x - x * (j.width / 2), y: centre.y }]]));
      const input = await waitFor(page, () => window.touchwalker.state().input?.turn_rad, 'a turn in the input');
      await sleep(3000);
      await touch.release();
      await sleep(1600);
      const log = await page.evaluate(() => {
        clearInterval(window.turnLog.timer);
        const { samples, releasedMs, releasedHeading, lag, latencyMs } = window.turnLog;
        return { samples, releasedMs, releasedHeading, lag, latencyMs };
      });
      // Unwrapped heading over time.
      let total = 0;
      const unwrapped = log.samples.map(([t, h], i) => {
        if (i > 0) {
          const d = h - log.samples[i - 1][1];
          total += Math.atan2(Math.sin(d), Math.cos(d));
        }
        return [t, total];
      });
      const at = (t) => unwrapped.reduce((best, s) => (Math.abs(s[0] - t) < Math.abs(best[0] - t) ? s : best))[1];
      const start = unwrapped.find(([, h]) => Math.abs(h) > 0.01)[0];
      const rate = (at(start + 2500) - at(start + 1000)) / 1.5;
      const released = at(log.releasedMs);
      const afterRelease = at(log.releasedMs + 1500) - released;
      // What was already on its way when the thumb lifted: one input-to-pose latency (as the page
      // measures it, its own processing included) of turning. After twice that, nothing.
      const inFlightSecs = (log.latencyMs ?? 100) / 1000;
      const settledMs = Math.max(300, 2 * log.latencyMs);
      const late = at(log.releasedMs + 1500) - at(log.releasedMs + settledMs);
      results.push({ x, input, rate, afterRelease, late, lag: log.lag, inFlightSecs, settledMs });
      await docScreenshot(page, `turning-${x === 1 ? 'full' : 'half'}`);
    }
    await page.evaluate(() => window.touchwalker.limitDrawing(0));
    console.log(`turning: ${JSON.stringify(results.map((r) => ({
      deflection: r.x, asked_deg_s: +(askedRateRadPerSec(r.x) * 180 / Math.PI).toFixed(1), measured_deg_s: +(r.rate * 180 / Math.PI).toFixed(1),
      latency_ms: Math.round(r.inFlightSecs * 1000), after_release_rad: +r.afterRelease.toFixed(3),
      [`after_${r.settledMs.toFixed(0)}ms_rad`]: +r.late.toFixed(3), camera_lag_max_rad: +r.lag.toFixed(3),
    })))}`);
    for (const r of results) {
      const asked = askedRateRadPerSec(r.x);
      assert.ok(r.input > 0, 'pushed left turns left');
      assert.ok(Math.abs(r.rate - asked) < 0.25 * asked, `deflection ${r.x}: ${r.rate.toFixed(3)} rad/s, asked ${asked.toFixed(3)}`);
      // After the release only what was already on its way turns (with a tick and 0.03 rad to spare).
      const inFlight = asked * (r.inFlightSecs + 1 / 30) + 0.03;
      assert.ok(Math.abs(r.afterRelease) < inFlight, `deflection ${r.x}: ${r.afterRelease.toFixed(3)} rad after the release (in flight: ${inFlight.toFixed(3)})`);
      assert.ok(Math.abs(r.late) < 0.02, `deflection ${r.x}: still turning ${r.late.toFixed(3)} rad from ${r.settledMs} ms after the release`);
      assert.ok(r.lag < 0.2, `deflection ${r.x}: the camera trailed the heading by up to ${r.lag.toFixed(3)} rad`);
    }
    assert.ok(results[1].rate > 2.5 * results[0].rate, 'a full push turns much faster than a half push');
  });
});
