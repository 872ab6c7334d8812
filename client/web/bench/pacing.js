// Benchmark (not in the test suite: on a loaded machine the 60 Hz reference and the slow walks
// swing by more than the 10 % it judges; docs/web-client.md): the walk does not depend on how
// often the page gets touch events. The same 12 s forward finger walk (pacing-walk.js) in
// headless Chromium against the real server and model, as touch events dispatched in the page
// (1) by a 16 ms timer on a page that draws one frame a second (a software-rendered frame holds
// the main thread for tens of ms, hundreds on a busy machine), so the timer comes as near 60 Hz
// as it can (the reference), (2) by the same timer with the page's CPU throttled 4x (DevTools
// Emulation.setCPUThrottlingRate) and drawing at full rate, so the timer fires at only a few Hz,
// (3) at 8 Hz, and (4) by the 16 ms timer on a page that holds its main thread 60-140 ms after
// each touch (a slow page whatever the machine's load: 5-8 Hz, its input timer waiting too). The
// distances of (2)-(4) must be within 10 % of (1), and no half second of the walk's middle may
// stall (stop-and-go). The figures are printed; a walk whose page could not even keep a slow
// tablet's rate (4 Hz throttled or busy, 6 Hz for the 8 Hz walk), and every walk when the
// reference itself stalled (a machine too busy for the comparison), is reported and not judged.
//
//   cd client/web && node --test bench/pacing.js
import assert from 'node:assert/strict';
import { after, before, describe, it } from 'node:test';
import { startBrowser, startServer } from '../tests/harness.js';
import { judgeWalks, walkOnce } from './pacing-walk.js';

const WALK = { durationMs: 12_000, steadyFromMs: 3000, steadyToMs: 11_000 };

describe('the walk does not depend on the touch-event rate', { timeout: 240_000 }, () => {
  const at = {};
  let server;
  before(async () => {
    server = await startServer();
    at.browser = await startBrowser();
    at.url = `http://${server.host}:${server.port}/`;
    at.cdp = await at.browser.page.context().newCDPSession(at.browser.page);
  });
  after(async () => {
    await at.cdp?.send('Emulation.setCPUThrottlingRate', { rate: 1 }).catch(() => {});
    await at.browser?.close();
    await server?.stop();
  });

  it('throttled 4x or touched at 8 Hz, the walk covers the distance of the 60 Hz one within 10 %, without stalls', async (t) => {
    const reference = await walkOnce(at, '60 Hz touches', { ...WALK, intervalMs: 16, drawFps: 1 });
    assert.ok(reference.distanceM > 5, `the reference walk goes somewhere: ${reference.distanceM} m`);
    const throttled = await walkOnce(at, 'CPU throttled x4, drawing at full rate', { ...WALK, intervalMs: 16, drawFps: 0, throttle: 4 });
    const slow = await walkOnce(at, '8 Hz touches', { ...WALK, intervalMs: 125, drawFps: 1 });
    const busy = await walkOnce(at, 'a busy page (held 60-140 ms after each touch)', { ...WALK, intervalMs: 16, drawFps: 1, busyMs: 100 });
    const judged = judgeWalks(t, assert, reference,
      [['throttled x4', throttled, 4], ['8 Hz touches', slow, 6], ['busy page', busy, 4]], WALK);
    if (!judged) t.skip('the page was too slow on this machine for either walk to be judged (see the diagnostics)');
    assert.deepEqual(at.browser.errors, []);
  });
});
