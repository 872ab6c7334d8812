// The tablet's clock on the server's (docs/protocol.md, clock probes; docs/lsl.md): the page's
// clock is shifted by a known amount (performance.now, the clock of its inputs' client_time_ms),
// and the session's best offset the server records from its probes in its first 11.5 s (the start
// burst and two windows after it, 30 probes) must match it within 5 ms, on loopback and behind a proxy that
// delays every chunk each way by 25 ms plus up to 10 ms of jitter.
import assert from 'node:assert/strict';
import { execFileSync } from 'node:child_process';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { after, before, describe, it } from 'node:test';
import { REPO, sleep, startBrowser, startProxy, startServer, waitFor } from './harness.js';

/** The shift injected into the page's performance.now (ms). */
const SHIFT_MS = 123_456.789;
const TOLERANCE_MS = 5;

function serverBinary() {
  return process.env.TOUCHWALKER_SERVER || path.join(REPO, 'target/release/touchwalker-server');
}

/** How long a session runs before its estimate is read: the burst (1 s) and two windows (5 s each). */
const MEASURE_MS = 11_500;

/** The recording's summary of `sessionId` once it has a clock estimate (polled). */
async function clockOf(db, sessionId) {
  for (let i = 0; i < 100; i++) {
    const listed = JSON.parse(execFileSync(serverBinary(), ['recordings', 'list', '--db', db, '--json'], { cwd: REPO }));
    const row = listed.find((s) => s.session_id === sessionId);
    if (row?.clock_offset_ms != null) return row;
    await sleep(100);
  }
  throw new Error(`no clock estimate recorded for session ${sessionId}`);
}

describe('the tablet clock measured against a known injected offset', () => {
  let server;
  let proxy;
  let browser;
  let work;
  let db;
  /** What each path measured: the recorded estimate and the offset the shift makes. */
  const measured = {};

  before(async () => {
    work = fs.mkdtempSync(path.join(os.tmpdir(), 'touchwalker-clock-'));
    db = path.join(work, 'rec.db');
    server = await startServer({ env: { TOUCHWALKER_RECORD: db, TOUCHWALKER_RECORD_BATCH_MS: '50' } });
    proxy = await startProxy(server, { delayMs: 25, jitterMs: 10 });
    browser = await startBrowser();
    await browser.page.context().addInitScript((shift) => {
      // The page's one clock: performance.now() and the events' time stamps (touches, messages).
      const now = performance.now.bind(performance);
      performance.now = () => now() + shift;
      const stamp = Object.getOwnPropertyDescriptor(Event.prototype, 'timeStamp').get;
      Object.defineProperty(Event.prototype, 'timeStamp', { get() { return stamp.call(this) + shift; } });
    }, SHIFT_MS);
    // One path after the other: two pages at once share one busy main thread's worth of CPU.
    measured.loopback = await measure(browser.page, `http://${server.host}:${server.port}/`);
    measured.proxy = await measure(await browser.page.context().newPage(), proxy.url);
  });

  after(async () => {
    await browser?.close();
    await proxy?.close();
    await server?.stop();
    if (work) fs.rmSync(work, { recursive: true, force: true });
  });

  /** Opens `page` at `url`; the recorded estimate and the offset the shift makes. */
  async function measure(page, url) {
    await page.goto(url);
    const state = await waitFor(page, () => {
      const s = window.touchwalker?.state();
      return s?.connected ? s : null;
    }, 'a session', 20_000);
    // Headless Chromium renders in software (a frame holds the main thread for tens of ms, where a
    // tablet's GPU takes a few): drawing once a second leaves the page's handlers prompt, as there.
    await page.evaluate(() => window.touchwalker.limitDrawing(1));
    await sleep(MEASURE_MS);
    // The page's clock is performance.now() + SHIFT_MS, and performance.now() is the wall clock
    // minus performance.timeOrigin: so the client's clock minus the server's is SHIFT_MS - timeOrigin.
    const timeOrigin = await page.evaluate(() => performance.timeOrigin);
    const row = await clockOf(db, state.session_id);
    return { row, expected: SHIFT_MS - timeOrigin };
  }

  it('within 5 ms on loopback', () => {
    const { row, expected } = measured.loopback;
    const error = row.clock_offset_ms - expected;
    console.log(`loopback: error ${error.toFixed(3)} ms, uncertainty ${row.clock_uncertainty_ms.toFixed(3)} ms`);
    assert.ok(Math.abs(error) < TOLERANCE_MS, `offset ${row.clock_offset_ms} ms, expected ${expected} ms`);
    assert.ok(Math.abs(error) <= row.clock_uncertainty_ms + 1, 'the stated uncertainty covers the error');
  });

  it('within 5 ms behind a delay proxy with jitter (25 ms + up to 10 ms each way)', () => {
    const { row, expected } = measured.proxy;
    const error = row.clock_offset_ms - expected;
    console.log(`delay proxy: error ${error.toFixed(3)} ms, uncertainty ${row.clock_uncertainty_ms.toFixed(3)} ms`);
    assert.ok(row.clock_uncertainty_ms >= 25, `the round trip passed the proxy: ${row.clock_uncertainty_ms} ms`);
    assert.ok(Math.abs(error) < TOLERANCE_MS, `offset ${row.clock_offset_ms} ms, expected ${expected} ms`);
  });
});
