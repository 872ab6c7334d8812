// What the browser tests stand on: the real server (the shipped model) as a child process, a TCP
// proxy between the page and the server that a test can cut and restore, headless Chromium
// (Debian's, per the design notes' recipe) and touch input dispatched through the DevTools
// protocol, so the page's own touch handlers run.
import { spawn } from 'node:child_process';
import fs from 'node:fs';
import net from 'node:net';
import os from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { chromium } from 'playwright-core';

export const REPO = path.resolve(path.dirname(fileURLToPath(import.meta.url)), '../../..');
export const ARTIFACTS = path.join(REPO, 'build/test-artifacts/web');
const WEB_DIR = path.join(REPO, 'build/web');
const CHROMIUM = process.env.TOUCHWALKER_CHROMIUM || '/usr/bin/chromium';

function serverBinary() {
  if (process.env.TOUCHWALKER_SERVER) return process.env.TOUCHWALKER_SERVER;
  const target = process.env.CARGO_TARGET_DIR ? path.resolve(REPO, process.env.CARGO_TARGET_DIR) : path.join(REPO, 'target');
  return path.join(target, 'release/touchwalker-server');
}

/**
 * Starts `touchwalker-server serve` on a free loopback port; resolves once /healthz answers.
 * `env` adds environment variables (e.g. TOUCHWALKER_STUDY_TOKEN).
 */
export async function startServer({ env = {} } = {}) {
  const binary = serverBinary();
  if (!fs.existsSync(binary)) throw new Error(`${binary} not found: run bash scripts/setup.sh`);
  if (!fs.existsSync(path.join(WEB_DIR, 'pkg/touchwalker_web_bg.wasm'))) {
    throw new Error(`${WEB_DIR} has no built client: run bash scripts/build-web.sh`);
  }
  const child = spawn(binary, ['serve', '--listen', '127.0.0.1:0', '--threads', '1', '--web-dir', WEB_DIR], {
    cwd: REPO,
    stdio: ['ignore', 'ignore', 'pipe'],
    env: { ...process.env, ...env },
  });
  // A test run that dies still takes its server with it.
  process.once('exit', () => child.kill('SIGKILL'));
  let log = '';
  const address = await new Promise((resolve, reject) => {
    const timer = setTimeout(() => reject(new Error(`the server did not start:\n${log}`)), 30_000);
    child.stderr.on('data', (chunk) => {
      log += chunk;
      const match = /address=(127\.0\.0\.1:\d+)/.exec(log);
      if (match) {
        clearTimeout(timer);
        resolve(match[1]);
      }
    });
    child.on('exit', (code) => reject(new Error(`the server exited (${code}):\n${log}`)));
  });
  for (let i = 0; ; i++) {
    try {
      if ((await fetch(`http://${address}/healthz`)).ok) break;
    } catch {
      if (i > 100) throw new Error(`/healthz never answered:\n${log}`);
    }
    await sleep(100);
  }
  const [host, port] = address.split(':');
  return {
    host,
    port: Number(port),
    log: () => log,
    /** A graceful stop (SIGTERM: the server says bye to every client). */
    stop: () => new Promise((resolve) => {
      if (child.exitCode !== null || child.signalCode !== null) return resolve();
      child.once('exit', resolve);
      child.kill('SIGTERM');
    }),
    /** A crash (SIGKILL: connections just drop). */
    kill: () => new Promise((resolve) => {
      if (child.exitCode !== null || child.signalCode !== null) return resolve();
      child.once('exit', resolve);
      child.kill('SIGKILL');
    }),
  };
}

/**
 * Copies `from` to `to`, each chunk `delayMs` plus up to `jitterMs` (uniform) later, in order (a
 * chunk never overtakes the one before: a TCP stream's bytes stay in order).
 */
function delayedPipe(from, to, delayMs, jitterMs) {
  const queue = [];
  let timer = null;
  let lastAt = 0;
  let ended = false;
  const pump = () => {
    timer = null;
    while (queue.length && queue[0].at <= performance.now()) {
      const { chunk } = queue.shift();
      if (!to.destroyed) to.write(chunk);
    }
    if (queue.length) timer = setTimeout(pump, queue[0].at - performance.now());
    else if (ended) to.end();
  };
  from.on('data', (chunk) => {
    lastAt = Math.max(lastAt, performance.now() + delayMs + Math.random() * jitterMs);
    queue.push({ chunk, at: lastAt });
    timer ??= setTimeout(pump, lastAt - performance.now());
  });
  from.on('end', () => {
    ended = true;
    if (!timer && !queue.length) to.end();
  });
}

/**
 * A TCP proxy on a free loopback port to `target`. `cut()` destroys every connection and refuses
 * new ones (the page sees the network drop); `restore()` lets connections through again;
 * `retarget(server)` sends new connections to another server (a restarted one), and while the
 * target is down connections are refused as a stopped server's would be. With `delayMs` and
 * `jitterMs`, every chunk each way arrives that much plus a uniform random part of the jitter late.
 */
export async function startProxy(target, { delayMs = 0, jitterMs = 0 } = {}) {
  const sockets = new Set();
  let open = true;
  const server = net.createServer((client) => {
    if (!open) {
      client.destroy();
      return;
    }
    const upstream = net.connect(target.port, target.host);
    upstream.on('error', () => client.destroy());
    for (const s of [client, upstream]) {
      sockets.add(s);
      s.on('close', () => sockets.delete(s));
      s.on('error', () => {});
    }
    client.on('close', () => upstream.destroy());
    upstream.on('close', () => client.destroy());
    if (delayMs || jitterMs) {
      // No Nagle: a small write (an echo) would wait for the last one's ACK, a delayed ACK's 40 ms.
      client.setNoDelay(true);
      upstream.setNoDelay(true);
      delayedPipe(client, upstream, delayMs, jitterMs);
      delayedPipe(upstream, client, delayMs, jitterMs);
    } else {
      client.pipe(upstream);
      upstream.pipe(client);
    }
  });
  await new Promise((resolve) => server.listen(0, '127.0.0.1', resolve));
  return {
    url: `http://127.0.0.1:${server.address().port}/`,
    cut() {
      open = false;
      for (const s of sockets) s.destroy();
    },
    restore() {
      open = true;
    },
    retarget(server) {
      target = server;
    },
    close: () => new Promise((resolve) => {
      for (const s of sockets) s.destroy();
      server.close(resolve);
    }),
  };
}

/**
 * Installed in every page of `startBrowser`: `window.testTouches`, the touch events the tests and
 * benchmarks dispatch in the page (where they come at a steady rate, unlike DevTools' touches).
 * - `change(was, next)`: the screen's touches go from `was` to `next` (Maps id -> Touch, each
 *   with its target): touchend for those lifted, touchmove for those still down, touchstart for
 *   those landed, each to its own target; returns `next`.
 * - `forwardWalk(nowMs, region, { newIdPerStroke })`: fingers 1 and 2 walking forward at `nowMs`
 *   (each strokes the region from ahead of the avatar to behind it for 0.6 of a 1 s period, the
 *   other half a period later; 1.1 m/s), as a Map for `change`; with `newIdPerStroke` a finger
 *   that lands again is a new touch, as on a screen.
 */
function installTestTouches() {
  const fire = (type, changed, all) => {
    for (const target of new Set(changed.map((t) => t.target))) {
      target.dispatchEvent(new TouchEvent(type, {
        bubbles: true, cancelable: true, touches: all,
        targetTouches: all.filter((t) => t.target === target),
        changedTouches: changed.filter((t) => t.target === target),
      }));
    }
  };
  window.testTouches = {
    change(was, next) {
      const lifted = [...was.values()].filter((t) => !next.has(t.identifier));
      const moved = [...next.values()].filter((t) => was.has(t.identifier));
      const landed = [...next.values()].filter((t) => !was.has(t.identifier));
      if (lifted.length) fire('touchend', lifted, [...was.values()].filter((t) => next.has(t.identifier)));
      if (moved.length) fire('touchmove', moved, moved);
      if (landed.length) fire('touchstart', landed, [...next.values()]);
      return next;
    },
    forwardWalk(nowMs, region, { newIdPerStroke = false } = {}) {
      const r = region.getBoundingClientRect();
      const fingers = new Map();
      [1, 2].forEach((id, foot) => {
        const phase = ((nowMs / 1000) + foot * 0.5) % 1;
        if (phase >= 0.6) return;
        const p = { x: foot === 0 ? 0.45 : 0.55, y: 0.67 - 0.34 * (phase / 0.6) };
        const touchId = newIdPerStroke ? id + 10 * Math.floor((nowMs / 1000) + foot * 0.5) : id;
        fingers.set(touchId, new Touch({ identifier: touchId, target: region, clientX: r.left + p.x * r.width, clientY: r.top + (1 - p.y) * r.height }));
      });
      return fingers;
    },
  };
}

/**
 * Headless Chromium with touch, a landscape tablet-sized viewport (or `viewport`), the browser's
 * own user agent (or `userAgent`), a CDP session, and `window.testTouches` in every page.
 */
export async function startBrowser({ viewport = { width: 1180, height: 820 }, userAgent } = {}) {
  const profile = fs.mkdtempSync(path.join(os.tmpdir(), 'touchwalker-chromium-'));
  const context = await chromium.launchPersistentContext(profile, {
    executablePath: CHROMIUM,
    hasTouch: true,
    viewport,
    ...(userAgent ? { userAgent } : {}),
    args: [
      '--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync',
    ],
  });
  await context.addInitScript(installTestTouches);
  const page = context.pages()[0] ?? (await context.newPage());
  const errors = [];
  page.on('pageerror', (error) => errors.push(error.message));
  page.on('console', (message) => {
    if (message.type() === 'error') errors.push(message.text());
  });
  const cdp = await context.newCDPSession(page);
  return {
    page,
    errors,
    touch: new Touchscreen(cdp),
    close: async () => {
      await context.close();
      fs.rmSync(profile, { recursive: true, force: true });
    },
  };
}

/**
 * Touch points through `Input.dispatchTouchEvent`: `set(points)` makes `points` (id -> {x, y},
 * page pixels) the fingers on the screen, sending the starts, moves and ends that take the
 * screen there.
 */
export class Touchscreen {
  constructor(cdp) {
    this.cdp = cdp;
    this.down = new Map();
    this.moving = [];
  }

  async set(points) {
    const list = (map) => [...map].map(([id, p]) => ({ id, x: p.x, y: p.y, radiusX: 8, radiusY: 8, force: 1 }));
    const lifted = [...this.down.keys()].filter((id) => !points.has(id));
    const landed = [...points.keys()].some((id) => !this.down.has(id));
    const moved = [...points].some(([id, p]) => this.down.has(id) && (this.down.get(id).x !== p.x || this.down.get(id).y !== p.y));
    this.down = new Map(points);
    if (lifted.length || landed) {
      // Lifts and landings are discrete events: wait until the page has them.
      await Promise.all(this.moving);
      this.moving = [];
      if (lifted.length) {
        const ended = lifted.map((id) => ({ id, x: 0, y: 0 }));
        await this.cdp.send('Input.dispatchTouchEvent', { type: 'touchEnd', touchPoints: ended });
      }
      if (landed) await this.cdp.send('Input.dispatchTouchEvent', { type: 'touchStart', touchPoints: list(points) });
    } else if (moved) {
      // Chromium hands moves to the page once per frame (the latest one); keep a couple in
      // flight so the fingers move at the page's frame rate rather than at half of it.
      this.moving.push(this.cdp.send('Input.dispatchTouchEvent', { type: 'touchMove', touchPoints: list(points) }));
      if (this.moving.length >= 3) await this.moving.shift();
    }
  }

  async release() {
    await Promise.all(this.moving);
    this.moving = [];
    if (this.down.size) await this.cdp.send('Input.dispatchTouchEvent', { type: 'touchEnd', touchPoints: [] });
    this.down.clear();
  }
}

/** A few real (DevTools) touch steps in the region, so the session has moved and taken input. */
export async function touchSteps(browser) {
  const r = await browser.page.evaluate(() => {
    const b = document.getElementById('region').getBoundingClientRect();
    return { left: b.left, top: b.top, width: b.width };
  });
  const at = (x, y) => ({ x: r.left + x * r.width, y: r.top + (1 - y) * r.width });
  for (let i = 0; i < 3; i++) {
    await browser.touch.set(new Map([[1, at(0.45, 0.65)]]));
    await browser.touch.set(new Map([[1, at(0.45, 0.4)]]));
    await browser.touch.release();
  }
}

export const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

/** Polls `probe` (a page function) until it returns something truthy. */
export async function waitFor(page, probe, what, timeoutMs = 10_000) {
  const started = Date.now();
  for (;;) {
    const value = await page.evaluate(probe);
    if (value) return value;
    if (Date.now() - started > timeoutMs) throw new Error(`timed out waiting for ${what}`);
    await sleep(50);
  }
}

/** [`waitFor`] that also waits through a page load (a study's page reloads between steps). */
export async function waitThrough(page, probe, what, timeoutMs = 10_000) {
  const started = Date.now();
  for (;;) {
    const value = await page.evaluate(probe).catch(() => null);
    if (value) return value;
    if (Date.now() - started > timeoutMs) throw new Error(`timed out waiting for ${what}`);
    await sleep(50);
  }
}

export async function screenshot(page, name) {
  fs.mkdirSync(ARTIFACTS, { recursive: true });
  const file = path.join(ARTIFACTS, `${name}.png`);
  await page.screenshot({ path: file });
  return file;
}

const DOC_IMAGES = path.join(REPO, 'docs/images');
/**
 * A screenshot for the docs: a JPEG in build/test-artifacts/web/, also written to docs/images/
 * when TOUCHWALKER_UPDATE_DOC_IMAGES=1 (so a normal test run leaves the tree alone).
 */
export async function docScreenshot(page, name) {
  fs.mkdirSync(ARTIFACTS, { recursive: true });
  const file = path.join(ARTIFACTS, `${name}.jpg`);
  await page.screenshot({ path: file, type: 'jpeg', quality: 72 });
  if (process.env.TOUCHWALKER_UPDATE_DOC_IMAGES === '1') {
    fs.mkdirSync(DOC_IMAGES, { recursive: true });
    fs.copyFileSync(file, path.join(DOC_IMAGES, `${name}.jpg`));
  }
  return file;
}
