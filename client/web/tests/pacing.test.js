// The walk does not depend on how often the page gets touch events (docs/web-client.md, "Inputs at
// a steady rate"): the short version of bench/pacing.js. A 6 s forward finger walk
// (pacing-walk.js) as touch events dispatched in the page by a 16 ms timer on a page drawing one
// frame a second (the reference, as near 60 Hz as the page gets), then by the same timer with the
// CPU throttled 4x and drawing at full rate (a few Hz), then at 8 Hz, then on a page that holds
// its main thread 60-140 ms after each touch (a slow page whatever the machine's load), each
// against the reference walked in the same run: within 10 % of its distance, no half second of its
// middle stalled. A walk whose page could not even keep a slow tablet's rate (under 4 Hz, 6 Hz for
// the 8 Hz walk: the machine too busy) is reported and not judged.
import assert from 'node:assert/strict';
import { after, before, describe, it } from 'node:test';
import { startBrowser, startServer } from './harness.js';
import { judgeWalks, walkOnce } from './pacing-walk.js';

const WALK = { durationMs: 6000, steadyFromMs: 2000, steadyToMs: 5500 };

describe('the walk does not depend on the touch-event rate', { timeout: 120_000 }, () => {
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

  it('throttled 4x or touched at 8 Hz, the walk covers the 60 Hz walk\'s distance within 10 %, without stalls', async (t) => {
    const reference = await walkOnce(at, '60 Hz touches', { ...WALK, intervalMs: 16, drawFps: 1 });
    assert.ok(reference.distanceM > 2.5, `the reference walk goes somewhere: ${reference.distanceM} m`);
    const throttled = await walkOnce(at, 'CPU throttled x4, drawing at full rate', { ...WALK, intervalMs: 16, drawFps: 0, throttle: 4 });
    const slow = await walkOnce(at, '8 Hz touches', { ...WALK, intervalMs: 125, drawFps: 1 });
    const busy = await walkOnce(at, 'a busy page (held 60-140 ms after each touch)', { ...WALK, intervalMs: 16, drawFps: 1, busyMs: 100 });
    const judged = judgeWalks(t, assert, reference,
      [['throttled x4', throttled, 4], ['8 Hz touches', slow, 6], ['busy page', busy, 4]], WALK);
    if (!judged) t.skip('the page was too slow on this machine for either walk to be judged (see the diagnostics)');
    assert.deepEqual(at.browser.errors, []);
  });
});
