// Benchmark (not in the test suite): touch-to-photon in the browser client, in headless Chromium
// against the real server and model. (1) Touch to the frame that shows the answer: a finger lands
// on or lifts from the region (DevTools touch events, at random moments), the page sends the
// input at once, and the time is taken from the event's own time stamp to the first drawn frame
// (its requestAnimationFrame time) whose newest pose applied that input; the pose then blends in
// over one tick (display.rs), so the answer is fully on screen a tick period later. (2) Input to
// pose while a finger slides (touch moves at the page's frame rate): the latency of every input a
// pose applied, with the just-in-time send (a lead before each pose's `next_input_by_ms`) on and
// off, drawing one frame a second (so the page's main thread is free). Headless Chromium draws in software and shows nothing: the time from a frame's start to
// its pixels on a real display (the frame's own work, frame-budget.js, plus up to one refresh) is
// not in these figures. Prints the figures; docs/web-client.md has the last run's.
//
//   node --test client/web/bench/touch-to-photon.js
import assert from 'node:assert/strict';
import { after, before, describe, it } from 'node:test';
import { sleep, startBrowser, startServer, waitFor } from '../tests/harness.js';

const TRIALS = 80;
const SLIDE_MS = 8000;

function percentiles(values) {
  const v = [...values].sort((a, b) => a - b);
  const at = (q) => v[Math.min(v.length - 1, Math.max(0, Math.ceil(q * v.length) - 1))];
  return { n: v.length, p50: at(0.5), p95: at(0.95), p99: at(0.99), max: v.at(-1) };
}
const shown = (p) => `p50 ${p.p50.toFixed(1)} / p95 ${p.p95.toFixed(1)} / p99 ${p.p99.toFixed(1)} ms (max ${p.max.toFixed(1)}, n = ${p.n})`;

/** In the page: records each touch event's time and the input it sent, and the first frame whose pose applied it. */
function instrument() {
  const trials = [];
  window.__touchToPhoton = trials;
  const record = (event) => {
    const state = window.touchwalker.state();
    trials.push({ type: event.type, touchMs: event.timeStamp, seq: state.sent_seq, frameMs: null });
  };
  for (const type of ['touchstart', 'touchend']) document.addEventListener(type, record);
  const frame = (ms) => {
    const applied = window.touchwalker.state().input_seq;
    for (const trial of trials) {
      if (trial.frameMs === null && applied !== null && trial.seq !== null && applied >= trial.seq) trial.frameMs = ms;
    }
    requestAnimationFrame(frame);
  };
  requestAnimationFrame(frame);
}

describe('touch-to-photon in the browser client', { timeout: 300_000 }, () => {
  let server;
  let browser;
  let region;
  before(async () => {
    server = await startServer();
    browser = await startBrowser();
    await browser.page.goto(`http://${server.host}:${server.port}/`);
    await waitFor(browser.page, () => window.touchwalker?.state().connected, 'the session to open');
    region = await browser.page.evaluate(() => {
      const b = document.getElementById('region').getBoundingClientRect();
      return { left: b.left, top: b.top, width: b.width };
    });
  });
  after(async () => {
    await browser?.close();
    await server?.stop();
  });
  const at = (x, y) => ({ x: region.left + x * region.width, y: region.top + (1 - y) * region.width });

  it('a touch is on screen within about a tick and a half; sent just in time, a sliding finger waits least', async () => {
    const { page } = browser;
    await page.evaluate(instrument);
    for (let i = 0; i < TRIALS; i++) {
      await sleep(40 + Math.random() * 120);
      if (i % 2 === 0) await browser.touch.set(new Map([[1, at(0.4 + 0.2 * Math.random(), 0.3 + 0.4 * Math.random())]]));
      else await browser.touch.release();
    }
    await sleep(500);
    const trials = await page.evaluate(() => window.__touchToPhoton);
    const answered = trials.filter((t) => t.frameMs !== null && t.seq !== null);
    const toFrame = percentiles(answered.map((t) => t.frameMs - t.touchMs));
    console.log(`# touch to the first frame showing the answering pose: ${shown(toFrame)}; fully blended in one tick (33.3 ms) later`);
    assert.ok(answered.length >= 0.9 * trials.length, `${answered.length} of ${trials.length} touches answered`);

    // The slides draw one frame a second: a software-rendered frame holds the main thread for tens
    // of ms (hundreds on a busy machine), and the page's timers and socket wait behind it.
    await page.evaluate(() => window.touchwalker.limitDrawing(1));
    const slide = async (justInTime) => {
      await page.evaluate((on) => window.touchwalker.justInTime(on), justInTime);
      await page.evaluate(() => window.touchwalker.latencies());
      const started = Date.now();
      let k = 0;
      while (Date.now() - started < SLIDE_MS) {
        const phase = (k++ % 40) / 40;
        await browser.touch.set(new Map([[1, at(0.45, 0.7 - 0.4 * phase)]]));
        await sleep(16);
      }
      await browser.touch.release();
      return page.evaluate(() => window.touchwalker.latencies());
    };
    for (const justInTime of [true, false, true]) {
      const { latencies_ms: samples, just_in_time: [made, missed, lead] } = await slide(justInTime);
      const p = percentiles(samples);
      console.log(`# sliding finger, just in time ${justInTime ? 'on' : 'off'}: input to pose ${shown(p)}`
        + (justInTime ? `; just-in-time sends so far: ${made} made their tick, ${missed} missed, lead ${lead.toFixed(1)} ms` : ''));
      assert.ok(p.n > 100, `latency measured for the slide's inputs: ${p.n}`);
    }
    assert.deepEqual(browser.errors, []);
  });
});
