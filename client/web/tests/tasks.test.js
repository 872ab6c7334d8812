// The study tasks in headless Chromium against the real server, the shipped model and the
// shipped scenes (served at /scenes/): every scene loads and is drawn (a screenshot of each goes
// to build/test-artifacts/web/scene-<name>.png; docs/images/ holds copies), a malformed scene is
// refused naming the file and the field, finger walking into S1's first hole is a fall that puts
// the avatar back at the start, and standing on a button for a second presses it. The rules are
// the client core's (wasm); the marks and the reset travel through the real session.
import assert from 'node:assert/strict';
import { after, before, describe, it } from 'node:test';
import { screenshot, sleep, startBrowser, startServer, waitFor } from './harness.js';

const SCENES = ['tutorial-1', 'tutorial-2', 'tutorial-3', 's1', 's2', 's3', 's4', 's5', 't2'];

const tasks = (page) => page.evaluate(() => window.touchwalker.tasks.state());
const pageState = (page) => page.evaluate(() => window.touchwalker.state());

/**
 * Finger walking forward for `durationMs` (each finger strokes from ahead of the avatar to behind
 * it, the other half a period later), as touch events dispatched in the page at 60 Hz; then the
 * fingers lift.
 */
async function walkForward(page, durationMs, stopWhen = 'false') {
  await page.evaluate(() => window.touchwalker.limitDrawing(8));
  await page.evaluate(([durationMs, stopWhen]) => new Promise((resolve) => {
    const stop = new Function(`return (${stopWhen})`);
    let stopped = false;
    const region = document.getElementById('region');
    let down = new Map();
    const started = performance.now();
    const timer = setInterval(() => {
      const now = performance.now() - started;
      stopped ||= stop();
      const next = now < durationMs && !stopped ? window.testTouches.forwardWalk(now, region) : new Map();
      down = window.testTouches.change(down, next);
      if (now >= durationMs || stopped) {
        clearInterval(timer);
        resolve();
      }
    }, 16);
  }), [durationMs, stopWhen]);
  await page.evaluate(() => window.touchwalker.limitDrawing(0));
}

describe('study tasks in the browser', () => {
  let server;
  let browser;
  let url;
  before(async () => {
    server = await startServer();
    browser = await startBrowser();
    url = `http://${server.host}:${server.port}/`;
  });
  after(async () => {
    await browser?.close();
    await server?.stop();
  });

  it('loads and draws every shipped scene', async () => {
    const { page } = browser;
    for (const name of SCENES) {
      await page.goto(`${url}?scene=${name}`);
      await waitFor(page, () => window.touchwalker?.state().connected, 'the session to open');
      const state = await waitFor(page, () => window.touchwalker.tasks.state().stage, `scene ${name} to load`);
      assert.equal(state.name, name);
      assert.equal(state.phase, 'waiting', 'a stage waits for its start card');
      // The start card shows the stage's title and instruction; then the scene is drawn alone.
      assert.match((await tasks(page)).card, new RegExp(state.title.replace(/[.*+?^${}()|[\]\\]/g, '\\$&')));
      assert.ok(await page.evaluate(() => window.touchwalker.tasks.start()), `${name} starts`);
      await sleep(1500);
      await screenshot(page, `scene-${name}`);
      const started = (await tasks(page)).stage;
      assert.equal(started.phase, 'running');
      assert.ok(started.marks.includes('task:stage_start'), `${name}: the start mark was sent: ${started.marks}`);
    }
    assert.deepEqual(browser.errors, []);
  });

  it('refuses a malformed scene naming the file and the field', async () => {
    const { page } = browser;
    await page.goto(url);
    await waitFor(page, () => window.touchwalker?.state().connected, 'the session to open');
    const error = await page.evaluate(() => window.touchwalker.tasks.loadSceneText('lab-draft.json', JSON.stringify({
      format: 'touchwalker-scene', version: 1, name: 'draft', title: 'Draft', instruction: '-',
      spawn: { origin_m: [0, 0] }, ground: [{ rect: { min_m: [-2, -1], max_m: [2, 9] } }],
      goals: [{ centre_m: [0, 8], radius_m: -0.5 }],
    })));
    assert.match(error, /scene lab-draft\.json: goals\[0\]\.radius_m is -0\.5/);
  });

  it('walking into a hole is a fall that puts the avatar back at the start', async () => {
    const { page } = browser;
    await page.goto(url);
    await waitFor(page, () => window.touchwalker?.state().connected, 'the session to open');
    // A trench across the whole ground 2.5 m ahead: walking forward steps into it (however the
    // slow software-rendered page makes the walk wander); the fingers lift once the fall counts.
    const error = await page.evaluate(() => window.touchwalker.tasks.loadSceneText('trench-test.json', JSON.stringify({
      format: 'touchwalker-scene', version: 1, name: 'trench-test', title: 'Trench', instruction: 'Walk ahead.',
      spawn: { origin_m: [0, 0] }, ground: [{ rect: { min_m: [-4, -2], max_m: [4, 12] } }],
      holes: [{ rect: { min_m: [-4, 2.5], max_m: [4, 4.5] } }], goals: [{ centre_m: [0, 10], radius_m: 0.8 }],
    })));
    assert.equal(error, '');
    assert.ok(await page.evaluate(() => window.touchwalker.tasks.start()));
    // The walk keeps the farthest the avatar got (window.farthestZ) until the fall.
    const stopAtFall = `(window.farthestZ = Math.max(window.farthestZ ?? 0, window.touchwalker.state().root?.[2] ?? 0),
      window.touchwalker.tasks.state().stage.metrics.falls > 0)`;
    await walkForward(page, 9000, stopAtFall);
    const fell = await waitFor(page, () => {
      const s = window.touchwalker.tasks.state().stage;
      return s.metrics.falls > 0 && { stage: s, farthest: window.farthestZ };
    }, 'a fall', 5000);
    assert.ok(fell.stage.marks.includes('task:fall'), `${fell.stage.marks}`);
    assert.ok(fell.farthest > 1.8, `the avatar reached the trench (${fell.farthest} m) before it fell`);
    // The server moves the avatar back to the spawn point (it walks on a little from there).
    const back = await waitFor(page, () => {
      const root = window.touchwalker.state().root;
      return root[2] < 1.2 && root;
    }, 'the reset to the start', 3000);
    assert.ok(Math.abs(back[0]) < 1.0, `back on the start line: root ${back}`);
    await screenshot(page, 'task-after-fall');
  });

  it('standing on a button for a second presses it', async () => {
    const { page } = browser;
    await page.goto(url);
    await waitFor(page, () => window.touchwalker?.state().connected, 'the session to open');
    // A scene with one large button ahead: a short walk onto it, then standing still (the page
    // is slow here, so the avatar stops wherever its last steps take it; the button is big).
    const error = await page.evaluate(() => window.touchwalker.tasks.loadSceneText('button-test.json', JSON.stringify({
      format: 'touchwalker-scene', version: 1, name: 'button-test', title: 'Button', instruction: 'Stand on it.',
      spawn: { origin_m: [0, 0] }, ground: [{ rect: { min_m: [-3, -2], max_m: [3, 8] } }],
      buttons: [{ centre_m: [0, 2.0], radius_m: 1.6 }], goals: [],
    })));
    assert.equal(error, '');
    assert.ok(await page.evaluate(() => window.touchwalker.tasks.start()));
    await walkForward(page, 4000, 'window.touchwalker.state().root[2] > 0.6');
    const pressed = await waitFor(page, () => {
      const s = window.touchwalker.tasks.state().stage;
      return s.metrics.button_presses > 0 && s;
    }, 'the button to be pressed', 8000).catch(async (e) => {
      throw new Error(`${e.message}: ${JSON.stringify(await pageState(page))} ${JSON.stringify((await tasks(page)).stage)}`);
    });
    assert.ok(pressed.marks.includes('task:button'), `${pressed.marks}`);
    assert.equal(pressed.phase, 'complete', 'its one button done, the stage is complete');
    await screenshot(page, 'task-button-pressed');
  });
});
