// A participant's whole motion journey in the browser, with nobody pressing Advance: a study of
// the shipped tutorial, Task 1 (S1–S5) and Task 2 in both conditions, joined by its link in
// headless Chromium against the real server, model, clips and scenes. A scripted participant
// (the bots' planner in the page's client core, `window.touchwalker.tasks.fingers()`) puts its
// fingers on the screen as touch events dispatched in the page — on the touch region, the facing
// stick and, in the joystick condition, the movement stick — at 60 Hz, and for the second
// condition at the page's own frame rate. Every stage's end must show its card with the way on
// (Next stage / Finish), and the study must reach the thank-you screen by the participant's own
// taps. The end cards of the first condition (and two of the second) are saved as screenshots
// (build/test-artifacts/web/journey-*.png; docs/images/ with TOUCHWALKER_UPDATE_DOC_IMAGES=1).
import assert from 'node:assert/strict';
import { spawnSync } from 'node:child_process';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { after, before, describe, it } from 'node:test';
import { ARTIFACTS, REPO, sleep, startBrowser, startServer, touchSteps, waitThrough } from './harness.js';

const ADMIN_TOKEN = 'admin-token-for-the-journey-test-42';
const work = fs.mkdtempSync(path.join(os.tmpdir(), 'touchwalker-journey-'));
const STUDY = path.join(work, 'journey.toml');
// The shipped procedure's motion steps only: the forms are tested in study.test.js.
fs.writeFileSync(STUDY, `id = "journey-test"
title = "Journey test"
conditions = ["touchwalker", "joystick"]
order = "fixed"
region_sizes = [0.75, 1.0, 1.25]
before = []
per_condition = [
  { kind = "tutorial", task = "tutorial", instruction = "First a short tutorial." },
  { kind = "task", task = "t1", instruction = "Task 1: five short courses." },
  { kind = "task", task = "t2", instruction = "Task 2: the river." },
]
after = [{ kind = "thanks" }]
`);
/** The longest one stage may take (s): the longest time limit and some. */
const STAGE_LIMIT_S = 150;

/**
 * In the page: the scripted participant's fingers, put on the screen as touch events every
 * `intervalMs` (0: every drawn frame) until `window.journeyDriver.stop()`.
 */
function startDriver(intervalMs) {
  const region = document.getElementById('region');
  const facing = document.getElementById('joystick');
  const moveStick = document.getElementById('move-stick');
  const FACING_ID = 1000;
  const STICK_ID = 1001;
  // Per element: id -> Touch down now.
  const down = new Map([[region, new Map()], [facing, new Map()], [moveStick, new Map()]]);
  const put = (target, next) => down.set(target, window.testTouches.change(down.get(target), next));
  const stickTouch = (el, id, [x, y]) => {
    const r = el.getBoundingClientRect();
    const radius = r.width / 2;
    return new Touch({ identifier: id, target: el, clientX: r.left + radius + x * radius * 0.95, clientY: r.top + radius - y * radius * 0.95 });
  };
  let running = true;
  const tick = () => {
    if (!running) return;
    const f = window.touchwalker.tasks.fingers();
    if (f) {
      const r = region.getBoundingClientRect();
      const fingers = new Map();
      if (!region.hidden && r.width > 0) {
        for (const [id, x, y] of f.touches) {
          fingers.set(id, new Touch({ identifier: id, target: region, clientX: r.left + x * r.width, clientY: r.top + (1 - y) * r.height }));
        }
      }
      put(region, fingers);
      const turning = Math.hypot(...f.facing) > 0.01 && facing.checkVisibility();
      put(facing, turning ? new Map([[FACING_ID, stickTouch(facing, FACING_ID, f.facing)]]) : new Map());
      const pushing = f.stick && Math.hypot(...f.stick) > 0.01;
      put(moveStick, pushing ? new Map([[STICK_ID, stickTouch(moveStick, STICK_ID, f.stick)]]) : new Map());
    }
    if (intervalMs > 0) setTimeout(tick, intervalMs);
    else requestAnimationFrame(tick);
  };
  tick();
  window.journeyDriver = {
    stop() {
      running = false;
      for (const target of down.keys()) put(target, new Map());
    },
  };
}

/**
 * A copy of a screenshot for the docs at half size in 128 colours (a small PNG; Pillow), when
 * TOUCHWALKER_UPDATE_DOC_IMAGES=1.
 */
function docCopy(file) {
  if (process.env.TOUCHWALKER_UPDATE_DOC_IMAGES !== '1') return;
  const script = 'import sys; from PIL import Image\n'
    + 'im = Image.open(sys.argv[1]).convert("RGB"); im = im.resize((im.width // 2, im.height // 2), Image.LANCZOS)\n'
    + 'im.quantize(128).save(sys.argv[2], optimize=True)';
  const shrink = spawnSync('python3', ['-c', script, file, path.join(REPO, 'docs/images', path.basename(file))], { encoding: 'utf8' });
  assert.equal(shrink.status, 0, shrink.stderr);
}

/** A scene whose goal is where the avatar starts (done at once), or far away with a time limit. */
function quickScene(name, { limitS = 0, goalZ = 0 } = {}) {
  return JSON.stringify({
    format: 'touchwalker-scene', version: 1, name, title: `Quick ${name}`, instruction: 'Nothing to do.',
    spawn: { origin_m: [0, 0] }, ground: [{ rect: { min_m: [-3, -2], max_m: [3, 30] } }],
    goals: [{ centre_m: [0, goalZ], radius_m: 1.5 }], time_limit_s: limitS,
  });
}

describe('the stages of a task follow one another', { timeout: 120_000 }, () => {
  let server;
  let browser;
  const scenes = path.join(work, 'quick-scenes');
  before(async () => {
    fs.mkdirSync(scenes, { recursive: true });
    for (const n of ['q1', 'q2', 'q3']) fs.writeFileSync(path.join(scenes, `${n}.json`), quickScene(n));
    fs.writeFileSync(path.join(scenes, 'q4.json'), quickScene('q4', { limitS: 2, goalZ: 25 }));
    fs.writeFileSync(path.join(scenes, 'tasks.json'), JSON.stringify({
      format: 'touchwalker-tasks', version: 1, tasks: [{ id: 'quick', title: 'Quick', stages: ['q1', 'q2', 'q3', 'q4'] }],
    }));
    server = await startServer({ env: { TOUCHWALKER_SCENES_DIR: scenes, TOUCHWALKER_RECORD: path.join(work, 'quick.db') } });
    browser = await startBrowser();
  });
  after(async () => {
    await browser?.close();
    await server?.stop();
  });

  it('each stage ends once with its card, a double tap on Next skips nothing, and the time limit ends a stage', async () => {
    const { page } = browser;
    await page.goto(`http://${server.host}:${server.port}/?task=quick`);
    await waitThrough(page, 'window.touchwalker?.state().connected', 'the session', 30_000);
    const seen = [];
    for (const name of ['q1', 'q2', 'q3', 'q4']) {
      const card = await waitThrough(page, `(() => { const t = window.touchwalker.tasks.state(); return t.card?.endsWith('Start') && t; })()`, `${name}'s start card`);
      assert.equal(card.stage.name, name);
      await page.click('.task-card button:text-is("Start")');
      // The session steps (and the rules see poses) once a finger has touched the region.
      if (name === 'q1') await touchSteps(browser);
      const end = await waitThrough(page, `(() => { const t = window.touchwalker.tasks.state(); return t.card !== null && !t.card.endsWith('Start') && t; })()`, `${name}'s end card`, 20_000);
      assert.equal(end.stage.name, name);
      // (Before `results` was in the hook, the stall below was what showed the double count.)
      if (end.results !== undefined) assert.equal(end.results, seen.length + 1, `${name} recorded once`);
      seen.push(end.card);
      // Two quick taps on the way on: one stage further, no more.
      await page.evaluate(() => { const b = document.querySelector('.task-card button'); b.click(); b.click(); });
    }
    assert.match(seen[0], /Quick q1: done in \d+\.\d s\./);
    assert.match(seen[3], /Quick q4: the time is up \(2 s\)\./);
    const done = await waitThrough(page, `(() => { const t = window.touchwalker.tasks.state(); return t.card?.includes('Quick: done') && t; })()`, 'the task done');
    assert.equal(done.results, 4);
    assert.deepEqual(browser.errors, []);
  });
});

describe('a participant plays every stage of both conditions without the experimenter', { timeout: 900_000 }, () => {
  let server;
  let browser;
  let base;
  before(async () => {
    server = await startServer({ env: { TOUCHWALKER_STUDY: STUDY, TOUCHWALKER_RECORD: path.join(work, 'journey.db'), TOUCHWALKER_ADMIN_TOKEN: ADMIN_TOKEN } });
    base = `http://${server.host}:${server.port}`;
    browser = await startBrowser();
  });
  after(async () => {
    await browser?.close();
    await server?.stop();
    fs.rmSync(work, { recursive: true, force: true });
  });

  it('every stage ends with its card and the way on; the study reaches the thank-you screen', async () => {
    const admin = { Authorization: `Bearer ${ADMIN_TOKEN}`, 'Content-Type': 'application/json' };
    const answer = await fetch(`${base}/study/api/participants`, { method: 'POST', headers: admin, body: '{"label":"J01"}' });
    const createdText = await answer.text();
    assert.equal(answer.status, 201, createdText);
    const created = JSON.parse(createdText);
    const { page } = browser;
    await page.goto(new URL(created.join, base).href);
    await waitThrough(page, "window.touchwalker?.study?.state().screen === 'waiting'", 'the waiting screen', 30_000);
    const startedStudy = await fetch(`${base}/study/api/participants/J01/start`, { method: 'POST', headers: admin });
    assert.equal(startedStudy.status, 200);
    const played = [];
    const started = Date.now();
    for (;;) {
      const screen = await waitThrough(page, `(() => {
        const s = window.touchwalker?.study?.state();
        return s && (s.screen === 'tutorial' || s.screen === 'task' || s.screen === 'done' || s.screen === 'thanks') && s;
      })()`, 'the next step', 60_000);
      if (screen.screen === 'thanks' || screen.screen === 'done') break;
      const condition = screen.step.condition;
      // The first condition's fingers at 60 Hz (the page draws at most 10 frames a second, so its
      // timers keep time in headless software rendering); the second's at the page's frame rate.
      const intervalMs = condition === 'touchwalker' ? 16 : 0;
      await waitThrough(page, 'window.touchwalker.state().connected', `the ${condition} session`, 30_000);
      await page.evaluate((fps) => window.touchwalker.limitDrawing(fps), intervalMs ? 10 : 0);
      await page.click('#study button:text("Begin")');
      for (;;) {
        const card = await waitThrough(page, '(() => { const t = window.touchwalker.tasks.state(); return t.card !== null && t; })()', 'a card', 30_000);
        if (card.card.includes('touch-region size')) {
          await page.click('.task-card button:text-is("×1")');
          continue;
        }
        if (!card.buttons.includes('Start')) break;
        const stage = card.stage.name;
        await page.click('.task-card button:text-is("Start")');
        const planned = await page.evaluate(() => window.touchwalker.tasks.beginBot());
        assert.equal(planned, '', `${stage}: the scripted participant plans the stage`);
        await page.evaluate(startDriver, intervalMs);
        const stageStarted = Date.now();
        if (played.length === 0) {
          // The experimenter pauses mid-stage: the participant's screen says so and the stage's
          // clock stands until Resume.
          await sleep(2000);
          await page.evaluate(() => window.journeyDriver.stop());
          assert.equal((await fetch(`${base}/study/api/participants/J01/pause`, { method: 'POST', headers: admin })).status, 200);
          await waitThrough(page, "window.touchwalker.study.state().screen === 'paused'", 'the pause on screen');
          const pausedAt = await page.evaluate(() => window.touchwalker.tasks.state().stage.view.elapsed_s);
          await sleep(3000);
          const later = await page.evaluate(() => window.touchwalker.tasks.state().stage);
          assert.ok(later.paused && Math.abs(later.view.elapsed_s - pausedAt) < 0.05, `the clock stood: ${pausedAt} -> ${later.view.elapsed_s}`);
          assert.equal((await fetch(`${base}/study/api/participants/J01/resume`, { method: 'POST', headers: admin })).status, 200);
          await waitThrough(page, "window.touchwalker.study.state().screen === null && !window.touchwalker.tasks.state().stage.paused", 'the task again');
          await page.evaluate(startDriver, intervalMs);
        }
        const end = await waitThrough(page, '(() => { const t = window.touchwalker.tasks.state(); return t.card !== null && t; })()',
          `${condition} ${stage}: its end card`, STAGE_LIMIT_S * 1000).catch(async (e) => {
          fs.mkdirSync(ARTIFACTS, { recursive: true });
          await page.screenshot({ path: path.join(ARTIFACTS, 'journey-failed.png') });
          throw new Error(`${e.message}: ${JSON.stringify(await page.evaluate(() => window.touchwalker.tasks.state()))}`);
        });
        await page.evaluate(() => window.journeyDriver.stop());
        const seconds = (Date.now() - stageStarted) / 1000;
        // The way on: exactly one button, Next stage or (the task's last stage) Finish.
        assert.equal(end.buttons.length, 1, `${condition} ${stage}: ${end.card}`);
        assert.match(end.buttons[0], /^(Next stage|Finish)$/, `${condition} ${stage}: ${end.card}`);
        assert.equal(end.stage.name, stage);
        assert.equal(end.stage.phase, 'complete');
        assert.equal(end.results, end.index + 1, `${condition} ${stage}: each stage recorded once`);
        const how = end.stage.metrics.completion_time_s === null ? 'time up' : `${end.stage.metrics.completion_time_s.toFixed(1)} s`;
        played.push(`${condition}:${stage}`);
        console.log(`# ${condition} ${stage}: ${how} (${seconds.toFixed(0)} s wall; falls ${end.stage.metrics.falls}, water ${end.stage.metrics.water_contacts}, hits ${end.stage.metrics.collisions})`);
        if (condition === 'touchwalker' || ['tutorial-1', 't2'].includes(stage)) {
          fs.mkdirSync(ARTIFACTS, { recursive: true });
          const file = path.join(ARTIFACTS, `journey-${condition}-${stage}.png`);
          await page.screenshot({ path: file, scale: 'css' });
          docCopy(file);
        }
        await page.click(`.task-card button:text-is("${end.buttons[0]}")`);
        // Finish ends the task: the study's next step (or its end) follows.
        if (end.buttons[0] === 'Finish') break;
      }
    }
    const stages = ['tutorial-1', 'tutorial-2', 'tutorial-3', 's1', 's2', 's3', 's4', 's5', 't2'];
    assert.deepEqual(played, [...stages.map((s) => `touchwalker:${s}`), ...stages.map((s) => `joystick:${s}`)]);
    await page.click('#study button:text("Finish")');
    await waitThrough(page, "window.touchwalker.study.state().status === 'done'", 'done');
    console.log(`# the whole journey, 18 stages: ${((Date.now() - started) / 1000).toFixed(0)} s`);
    const errors = browser.errors.filter((e) => !/favicon/.test(e));
    assert.deepEqual(errors, [], 'no page errors');
  });
});
