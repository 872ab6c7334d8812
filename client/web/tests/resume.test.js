// Links and stages that survive a reload and a server restart (docs/study.md §4, §7), in headless
// Chromium against the real server (studies/example.toml, the shipped model and clips) recording
// to a real SQLite file, the page reaching it through a TCP proxy so that a restarted server
// (killed, started again on the same recording) is found at the same address:
// - a participant who reloads mid-task continues at the stage they reached (not the step's
//   Begin, not the region-size choice), in the TouchWalker and in the joystick condition;
// - the server is killed mid-stage and started again on the same file: the participant's open
//   page, with the same link, reconnects and continues at that stage (which starts again), and
//   a reload after the restart lands there too; the dashboard says the server restarted;
// - a second tab with a dead link (one made void by "New link", one never issued) says to ask
//   for a new link and stops asking the server, so the valid link on the same address is never
//   locked out (the limit is set to 3 failures a minute here); a void link never counts at all,
//   and a lockout of participant links never makes the dashboard's API answer 429.
// The stages before the one resumed are skipped with the task UI's own "next stage" (the done
// card's action), since playing them is the full-journey test's job; the resumed stage is then
// started and walked with touches (the DevTools protocol's, and for finger walking also touch
// events dispatched in the page at 60 Hz).
// Screenshots: build/test-artifacts/web/study-{resumed-stage,link-refused,dashboard-restarted}.jpg
// (docs/images/ with TOUCHWALKER_UPDATE_DOC_IMAGES=1).
import assert from 'node:assert/strict';
import { spawnSync } from 'node:child_process';
import fs from 'node:fs';
import http from 'node:http';
import os from 'node:os';
import path from 'node:path';
import { after, before, describe, it } from 'node:test';
import { docScreenshot, sleep, startBrowser, startProxy, startServer, touchSteps, waitFor, waitThrough } from './harness.js';

const ADMIN_TOKEN = 'admin-token-for-the-resume-test-4567';
const MAX_FAILED = 3;
const work = fs.mkdtempSync(path.join(os.tmpdir(), 'touchwalker-resume-'));
const DB = path.join(work, 'study.db');
const SERVER_ENV = {
  TOUCHWALKER_STUDY: 'studies/example.toml', TOUCHWALKER_RECORD: DB, TOUCHWALKER_ADMIN_TOKEN: ADMIN_TOKEN,
  TOUCHWALKER_MAX_FAILED_TOKENS_PER_MINUTE: String(MAX_FAILED),
};

let server;
let proxy;
let base;
let participant;
let experimenter;

/** A study API call through the proxy (the page's own way in: 127.0.0.1 to the server). */
async function call(route, { token, method = 'GET', body } = {}) {
  const response = await fetch(`${base}/study/api/${route}`, {
    method,
    headers: { ...(token ? { Authorization: `Bearer ${token}` } : {}), ...(body ? { 'Content-Type': 'application/json' } : {}) },
    body: body ? JSON.stringify(body) : undefined,
  });
  const text = await response.text();
  return { status: response.status, text, json: () => JSON.parse(text) };
}

async function ok(route, options) {
  const r = await call(route, options);
  assert.ok(r.status < 300, `${options?.method ?? 'GET'} ${route}: ${r.status} ${r.text}`);
  return r.json();
}

const admin = (route, body) => ok(route, { token: ADMIN_TOKEN, method: body === undefined ? 'GET' : 'POST', body });

/** A request straight to the server from another loopback address (its own failure book). */
function fromOtherAddress(route, token) {
  return new Promise((resolve, reject) => {
    const request = http.get({
      host: server.host, port: server.port, path: `/study/api/${route}`, localAddress: '127.0.0.2',
      headers: { Authorization: `Bearer ${token}` },
    }, (response) => {
      let text = '';
      response.on('data', (c) => { text += c; });
      response.on('end', () => resolve({ status: response.statusCode, text }));
    });
    request.on('error', reject);
  });
}

function sql(query) {
  const script = 'import json,sqlite3,sys; c=sqlite3.connect(sys.argv[1]); print(json.dumps([list(r) for r in c.execute(sys.argv[2])]))';
  const run = spawnSync('python3', ['-c', script, DB, query], { encoding: 'utf8' });
  assert.equal(run.status, 0, run.stderr);
  return JSON.parse(run.stdout);
}

const tokenOf = (p) => new URL(p.join, base).searchParams.get('token');

/** Consent and the demographic form over the participant API, so the page opens at the tutorial. */
async function toTheTutorial(token) {
  await ok('me/step', { token, method: 'POST', body: { done: 0 } });
  const answers = { age: 30, gender: 'woman', dominant_hand: 'right', vj_familiarity: 3, hand_length_cm: 18 };
  await ok('me/answers', { token, method: 'POST', body: { form: 'demographics', answers } });
  await ok('me/step', { token, method: 'POST', body: { done: 1 } });
}

const tasks = (page) => page.evaluate(() => window.touchwalker.tasks.state());
const root = (page) => page.evaluate(() => window.touchwalker.state().root);

/** The stage card shows `name`'s start (not a done card, not the region-size choice). */
async function atStageStart(page, name, what) {
  try {
    return await waitThrough(page, `(() => { const t = window.touchwalker?.tasks?.state(); return t?.stage?.name === ${JSON.stringify(name)}
      && t.stage.phase === 'waiting' && t.card?.includes('Start') && !t.card.includes('touch-region') && t; })()`, what, 30_000);
  } catch (e) {
    const seen = await page.evaluate(() => {
      const t = window.touchwalker?.tasks?.state();
      return { stage: t?.stage?.name, phase: t?.stage?.phase, card: t?.card, index: t?.index, study: window.touchwalker?.study?.state().screen };
    }).catch((error) => error.message);
    throw new Error(`${e.message}: the page shows ${JSON.stringify(seen)}`);
  }
}

/**
 * Finger walking forward for `durationMs`: two fingers stroking down the region half a period
 * apart, as touch events dispatched in the page at 60 Hz (tasks.test.js's walk).
 */
async function fingerWalk(page, durationMs) {
  await page.evaluate((durationMs) => new Promise((resolve) => {
    const region = document.getElementById('region');
    let down = new Map();
    const started = performance.now();
    const timer = setInterval(() => {
      const now = performance.now() - started;
      down = window.testTouches.change(down, now < durationMs ? window.testTouches.forwardWalk(now, region) : new Map());
      if (now >= durationMs) {
        clearInterval(timer);
        resolve();
      }
    }, 16);
  }), durationMs);
}

/** Starts the shown stage with its card's button and walks: finger steps, or the movement stick. */
async function startAndWalk(page, condition) {
  await page.click('.task-card button:text("Start")');
  await waitFor(page, "window.touchwalker.tasks.state().stage.phase === 'running'", 'the stage to run');
  const from = await root(page);
  await page.evaluate(() => window.touchwalker.limitDrawing(8));
  if (condition === 'joystick') {
    const r = await page.evaluate(() => {
      const b = document.getElementById('move-stick').getBoundingClientRect();
      return { left: b.left, top: b.top, width: b.width };
    });
    await participant.touch.set(new Map([[11, { x: r.left + r.width / 2, y: r.top + r.width * 0.2 }]]));
    await sleep(2500);
    await participant.touch.release();
  } else {
    await touchSteps(participant);
    await fingerWalk(page, 4000);
  }
  await page.evaluate(() => window.touchwalker.limitDrawing(0));
  await sleep(500);
  const to = await root(page);
  const metres = Math.hypot(to[0] - from[0], to[2] - from[2]);
  assert.ok(metres > 0.2, `${condition}: the avatar walked in the resumed stage (${metres.toFixed(2)} m)`);
  return metres;
}

describe('links and stages survive a reload and a server restart', { timeout: 420_000 }, () => {
  const people = {};

  before(async () => {
    server = await startServer({ env: SERVER_ENV });
    proxy = await startProxy(server);
    base = proxy.url.replace(/\/$/, '');
    participant = await startBrowser();
    experimenter = await startBrowser({ viewport: { width: 1440, height: 960 } });
    for (const label of ['P01', 'P02']) people[label] = await admin('participants', { label });
    assert.deepEqual(people.P01.order, ['touchwalker', 'joystick']);
    assert.deepEqual(people.P02.order, ['joystick', 'touchwalker']);
    for (const label of ['P01', 'P02']) {
      await admin(`participants/${label}/start`, {});
      await toTheTutorial(tokenOf(people[label]));
    }
  });

  after(async () => {
    await participant?.close();
    await experimenter?.close();
    await server?.stop();
    await proxy?.close();
    fs.rmSync(work, { recursive: true, force: true });
  });

  for (const [label, condition] of [['P02', 'joystick'], ['P01', 'touchwalker']]) {
    it(`${condition}: a reload mid-task continues at the stage reached`, async () => {
      const { page } = participant;
      await page.goto(new URL(people[label].join, base).href);
      await waitThrough(page, "window.touchwalker?.study?.state().screen === 'tutorial'", 'the tutorial step', 30_000);
      await waitFor(page, () => window.touchwalker.state().connected, 'the tutorial session', 30_000);
      await page.click('#study button:text("Begin")');
      if (condition === 'touchwalker') {
        await waitFor(page, "window.touchwalker.tasks.state().card?.includes('touch-region size')", 'the region-size choice');
        await page.click('.task-card button:text("×1.25")');
      }
      await atStageStart(page, 'tutorial-1', 'the first stage');
      // On to the second stage (what the done card's button does), started and walked.
      await page.evaluate(() => window.touchwalker.tasks.nextStage());
      await atStageStart(page, 'tutorial-2', 'the second stage');
      await startAndWalk(page, condition);
      const me = await ok('me', { token: tokenOf(people[label]) });
      assert.deepEqual([me.me.current, me.me.stage], [2, 1], 'the server has the stage reached');
      assert.deepEqual(sql(`SELECT step_index, stage_index FROM study_progress WHERE participant = '${label}'`), [[2, 1]]);

      await page.reload();
      const resumed = await atStageStart(page, 'tutorial-2', 'the reloaded page at the second stage');
      assert.equal(resumed.index, 1);
      assert.equal(await page.evaluate(() => window.touchwalker.study.state().screen), null, 'no Begin screen again');
      await waitFor(page, () => window.touchwalker.state().connected, 'the session after the reload', 30_000);
      assert.equal((await page.evaluate(() => window.touchwalker.state())).condition, condition);
      if (condition === 'touchwalker') {
        assert.equal(await page.evaluate(() => window.touchwalker.state().region_px > 0 && document.getElementById('hud-region').textContent.length > 0), true);
        assert.equal(sql("SELECT region_scale FROM study_participants WHERE participant = 'P01'")[0][0], 1.25);
        await docScreenshot(page, 'study-resumed-stage');
      }
      await startAndWalk(page, condition);
      assert.deepEqual(participant.errors, [], 'no page errors');
    });
  }

  it('the server restarted mid-stage: the same page and link continue there; dead links in another tab lock nothing out', async () => {
    const { page } = participant;
    const p01 = tokenOf(people.P01);
    // The experimenter watches.
    await experimenter.page.goto(`${base}/study/#admin=${ADMIN_TOKEN}`);
    await waitFor(experimenter.page, 'window.dashboard?.state().loaded && window.dashboard.state().streamOpen', 'the dashboard');
    // P01's page is in the tutorial's second stage, running.
    assert.equal((await tasks(page)).stage.phase, 'running');
    const before = await page.evaluate(() => window.touchwalker.state().session_id);

    await server.kill();
    server = await startServer({ env: SERVER_ENV });
    proxy.retarget(server);

    // The same page reconnects (a new session: the old one died with the process) and shows the
    // stage's start again, since its run was cut.
    await waitFor(page, () => window.touchwalker.state().connected && window.touchwalker.state().new_sessions >= 1, 'the page to reconnect', 60_000);
    assert.notEqual(await page.evaluate(() => window.touchwalker.state().session_id), before);
    await atStageStart(page, 'tutorial-2', 'the same stage after the restart');
    assert.equal(await page.evaluate(() => window.touchwalker.study.state().refused), null, 'the link still works');
    await startAndWalk(page, 'touchwalker');
    const marks = sql("SELECT COUNT(*) FROM events e JOIN sessions s ON s.session_id = e.session_id WHERE s.participant = 'P01' AND e.label = 'task:stage_start' AND e.data LIKE '%tutorial-2%'");
    assert.ok(marks[0][0] >= 3, `the stage started again in the new session: ${marks[0][0]} starts`);

    // The dashboard says the server restarted, and that links still work.
    await waitFor(experimenter.page, 'window.dashboard.state().restartedMs !== null', 'the restart banner', 20_000);
    assert.match(await experimenter.page.textContent('#restart-banner'), /restarted.*still works/s);
    await experimenter.page.locator('#participants').scrollIntoViewIfNeeded();
    await docScreenshot(experimenter.page, 'study-dashboard-restarted');
    const rows = await experimenter.page.evaluate(() => window.dashboard.state().participants);
    assert.equal(rows.find((p) => p.participant === 'P01').join, undefined, 'a link from before the restart is not shown');
    assert.match(await experimenter.page.textContent('tr[data-participant="P01"]'), /from before the restart/);

    // P02 gets a new link, so the one P02 had is void.
    const voidToken = tokenOf(people.P02);
    await admin('participants/P02/link', {});
    // Dead links in a second tab: a void one and one this recording never issued.
    const second = await page.context().newPage();
    const asked = [];
    second.on('request', (r) => { if (r.url().includes('/study/api/me')) asked.push(r.url()); });
    try {
      for (const [token, status, said] of [[voidToken, 410, /no longer works: the experimenter gave a new link/], ['0123456789abcdef'.repeat(3), 401, /does not know this link.*new one/s]]) {
        asked.length = 0;
        await second.goto(`${base}/?study=touchwalker-vs-joystick-example&token=${token}`);
        await waitThrough(second, `window.touchwalker?.study?.state().refused === ${status}`, `the ${status} refusal`, 15_000);
        const shown = await second.evaluate(() => window.touchwalker.study.state());
        assert.match(shown.text, /^Please ask the experimenter for a new link/);
        assert.match(shown.text, said);
        assert.equal(shown.polling, false);
        if (status === 410) await docScreenshot(second, 'study-link-refused');
        await sleep(5000);
        assert.equal(asked.length, 1, `the refused tab asked once and stopped: ${asked.length} requests`);
      }
      // Meanwhile the valid link on the same address goes on.
      assert.equal((await call('me', { token: p01 })).status, 200);
      assert.equal(await page.evaluate(() => window.touchwalker.study.state().refused), null);
    } finally {
      await second.close();
    }
    // A void link never counts, however often it is tried; the valid one still opens.
    for (let k = 0; k < MAX_FAILED + 3; k++) assert.equal((await call('me', { token: voidToken })).status, 410);
    assert.equal((await call('me', { token: p01 })).status, 200, 'not locked out by void links');

    // After the restart a reload lands at the stage too.
    await page.reload();
    await atStageStart(page, 'tutorial-2', 'the reloaded page after the restart');
    // The page's polls while the server was down fail as network errors (Chromium logs them);
    // an HTTP refusal would still show here.
    const errors = participant.errors.filter((e) => !/^Failed to load resource: net::ERR_/.test(e));
    assert.deepEqual(errors, [], 'no page errors');
  });

  it('a lockout of participant links never makes the dashboard API answer 429', async () => {
    // Another loopback address spends its failed attempts on unknown links...
    for (let k = 0; k < MAX_FAILED; k++) assert.equal((await fromOtherAddress('me', `guess-${k}`)).status, 401);
    const locked = await fromOtherAddress('me', tokenOf(people.P01));
    assert.equal(locked.status, 429, locked.text);
    // ...and its admin requests still answer.
    const state = await fromOtherAddress('state', ADMIN_TOKEN);
    assert.equal(state.status, 200, state.text);
  });
});
