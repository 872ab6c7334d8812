// The web client's frame budget in headless Chromium against the real server and the shipped
// model: a participant walking in circles (two fingers at 60 Hz touch events, a thumb holding a
// gentle turn, a pause every half minute) for `--minutes`, sampling every `--every` seconds the
// page's own work per drawn frame (the display loop: wasm playback and IK, three.js scene update
// and draw calls, finger markers), all of its script time per frame (DevTools' ScriptDuration,
// touch handlers and input sending included), the frame rate, the JS heap, DOM nodes, listeners
// and the wasm memory. Prints a table and a summary with the machine.
//
//   node client/web/bench/frame-budget.js               # 1 minute
//   node client/web/bench/frame-budget.js --minutes 10  # the documented 10-minute run
//
// Needs what the browser tests need (bash scripts/setup.sh). Software rendering (no GPU here)
// draws far fewer frames than a tablet; the per-frame script figures are what carry over.
import os from 'node:os';
import { startBrowser, startServer, sleep, waitFor } from '../tests/harness.js';

function arg(name, fallback) {
  const i = process.argv.indexOf(`--${name}`);
  if (i < 0) return fallback;
  const value = Number(process.argv[i + 1]);
  if (!Number.isFinite(value) || value <= 0) {
    console.error(`frame-budget.js: --${name} needs a positive number, not "${process.argv[i + 1]}"`);
    process.exit(2);
  }
  return value;
}
const minutes = arg('minutes', 1);
const everySecs = arg('every', minutes >= 5 ? 60 : 15);

/** In the page: walk in circles with real TouchEvents until `window.benchStop` is set. */
function walkInCircles() {
  const region = document.getElementById('region');
  const stick = document.getElementById('joystick');
  let down = new Map();
  const started = performance.now();
  window.benchTimer = setInterval(() => {
    const now = performance.now() - started;
    const next = new Map();
    // 25 s of walking, 5 s standing, round and round.
    if (now % 30_000 < 25_000 && !window.benchStop) {
      for (const [id, touch] of window.testTouches.forwardWalk(now, region)) next.set(id, touch);
      const j = stick.getBoundingClientRect();
      next.set(3, new Touch({ identifier: 3, target: stick, clientX: j.left + j.width / 2 - 0.4 * j.width / 2, clientY: j.top + j.height / 2 }));
    }
    down = window.testTouches.change(down, next);
    if (window.benchStop && !down.size) clearInterval(window.benchTimer);
  }, 16);
}

const server = await startServer();
const browser = await startBrowser({ viewport: { width: 1280, height: 800 } });
const { page } = browser;
const cdp = await page.context().newCDPSession(page);
await cdp.send('Performance.enable');
const metrics = async () => Object.fromEntries((await cdp.send('Performance.getMetrics')).metrics.map((m) => [m.name, m.value]));
const rows = [];
try {
  await page.goto(`http://${server.host}:${server.port}/`);
  await waitFor(page, () => window.touchwalker?.state().connected, 'the session', 20_000);
  await page.evaluate(walkInCircles);
  const version = await browser.page.context().browser()?.version?.() ?? (await cdp.send('Browser.getVersion')).product;
  const cpu = os.cpus()[0]?.model ?? 'unknown CPU';
  console.log(`frame budget: ${minutes} min, a sample every ${everySecs} s; ${cpu}, ${os.cpus().length} cores; ${version}, headless, software rendering; 1280x800`);
  console.log('  t (s)  fps   frame work ms (mean / p50 / p95 / max)   script ms/frame   JS heap MB   wasm MB   DOM nodes   listeners   walked m');
  let last = await metrics();
  let lastFrames = (await page.evaluate(() => window.touchwalker.frameWork(1))).frames;
  let lastTime = Date.now();
  const startRoot = (await page.evaluate(() => window.touchwalker.state())).root;
  let walked = 0;
  let lastRoot = startRoot;
  const deadline = Date.now() + minutes * 60_000;
  while (Date.now() < deadline) {
    // Track the distance walked every second (it goes round in circles).
    for (let i = 0; i < everySecs && Date.now() < deadline; i++) {
      await sleep(1000);
      const root = (await page.evaluate(() => window.touchwalker.state())).root;
      walked += Math.hypot(root[0] - lastRoot[0], root[2] - lastRoot[2]);
      lastRoot = root;
    }
    const now = await metrics();
    const work = await page.evaluate(() => window.touchwalker.frameWork(600));
    const s = await page.evaluate(() => window.touchwalker.state());
    const frames = work.frames - lastFrames;
    const secs = (Date.now() - lastTime) / 1000;
    const row = {
      t: Math.round(rows.length ? rows[rows.length - 1].t + secs : secs),
      fps: frames / secs,
      work,
      scriptMsPerFrame: ((now.ScriptDuration - last.ScriptDuration) * 1000) / Math.max(1, frames),
      heapMb: now.JSHeapUsedSize / 1e6,
      wasmMb: work.wasm_bytes / 1e6,
      nodes: now.Nodes,
      listeners: now.JSEventListeners,
      walked,
      connected: s.connected,
    };
    rows.push(row);
    console.log(`  ${String(row.t).padStart(5)}  ${row.fps.toFixed(1).padStart(4)}   ${[work.mean_ms, work.p50_ms, work.p95_ms, work.max_ms].map((v) => v.toFixed(2)).join(' / ').padEnd(36)}   ${row.scriptMsPerFrame.toFixed(2).padStart(15)}   ${row.heapMb.toFixed(1).padStart(10)}   ${row.wasmMb.toFixed(1).padStart(7)}   ${String(row.nodes).padStart(9)}   ${String(row.listeners).padStart(9)}   ${walked.toFixed(0).padStart(8)}`);
    last = now;
    lastFrames = work.frames;
    lastTime = Date.now();
  }
  await page.evaluate(() => { window.benchStop = true; });
  const first = rows[0];
  const lastRow = rows[rows.length - 1];
  const heaps = rows.map((r) => r.heapMb);
  const works = rows.map((r) => r.work.mean_ms);
  console.log(`summary: frame work mean ${Math.min(...works).toFixed(2)}-${Math.max(...works).toFixed(2)} ms (p95 up to ${Math.max(...rows.map((r) => r.work.p95_ms)).toFixed(2)} ms), script ${Math.min(...rows.map((r) => r.scriptMsPerFrame)).toFixed(2)}-${Math.max(...rows.map((r) => r.scriptMsPerFrame)).toFixed(2)} ms/frame, ${Math.min(...rows.map((r) => r.fps)).toFixed(1)}-${Math.max(...rows.map((r) => r.fps)).toFixed(1)} fps; JS heap ${first.heapMb.toFixed(1)} -> ${lastRow.heapMb.toFixed(1)} MB (range ${Math.min(...heaps).toFixed(1)}-${Math.max(...heaps).toFixed(1)}), wasm ${first.wasmMb.toFixed(1)} -> ${lastRow.wasmMb.toFixed(1)} MB, DOM nodes ${first.nodes} -> ${lastRow.nodes}, listeners ${first.listeners} -> ${lastRow.listeners}; walked ${walked.toFixed(0)} m; connected throughout: ${rows.every((r) => r.connected)}`);
  if (browser.errors.length) console.log(`page errors: ${browser.errors.join('; ')}`);
} finally {
  await browser.close();
  await server.stop();
}
