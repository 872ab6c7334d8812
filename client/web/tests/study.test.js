// A whole study run by machine (docs/study.md), against the real server with the shipped study
// file (studies/example.toml), model, joystick clips and scenes, recording to SQLite: a scripted
// experimenter in headless Chromium creates the participants in the dashboard and starts them;
// bot participants join with the tokens of their join links, answer the forms over the
// participant API (scripted answers) and play every tutorial and task of both conditions in
// their assigned (counterbalanced) orders with `touchwalker-client bot --task`; the dashboard
// shows their live sessions; the experimenter ends each interview. Then the recording holds
// every participant, answer and step, and the analysis (`python3 -m touchwalker_study analyze`,
// when that package is present) writes its report. Also a participant in the browser walks
// through consent, the demographic form, the region-size choice and the questionnaire one item
// per screen; and the access rules: a participant token reaches neither the dashboard's API nor
// another participant's data, no token no data, an ended study voids every link, and no token
// appears in the server's log. Screenshots: build/test-artifacts/web/study-*.jpg (docs/images/
// with TOUCHWALKER_UPDATE_DOC_IMAGES=1); the analysis report: build/test-artifacts/web/study-report/.
import assert from 'node:assert/strict';
import { spawn, spawnSync } from 'node:child_process';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { after, before, describe, it } from 'node:test';
import { ARTIFACTS, REPO, docScreenshot, startBrowser, startServer, waitFor, waitThrough } from './harness.js';

const ADMIN_TOKEN = 'admin-token-for-the-study-test-0123';
const BOT_PARTICIPANTS = 6;
const CLIENT = path.join(process.env.CARGO_TARGET_DIR ? path.resolve(REPO, process.env.CARGO_TARGET_DIR) : path.join(REPO, 'target'), 'release/touchwalker-client');
const work = fs.mkdtempSync(path.join(os.tmpdir(), 'touchwalker-study-'));
const DB = path.join(work, 'study.db');

let server;
let experimenter;
let base;

async function call(route, { token, method = 'GET', body } = {}) {
  const response = await fetch(`${base}/study/api/${route}`, {
    method,
    headers: { ...(token ? { Authorization: `Bearer ${token}` } : {}), ...(body && method !== 'GET' ? { 'Content-Type': 'application/json' } : {}) },
    body: body && method !== 'GET' ? JSON.stringify(body) : undefined,
  });
  const text = await response.text();
  return { status: response.status, text, json: () => JSON.parse(text) };
}

async function ok(route, options) {
  const r = await call(route, options);
  assert.ok(r.status < 300, `${options?.method ?? 'GET'} ${route}: ${r.status} ${r.text}`);
  return r.json();
}

/** Rows of a query on the recording (python3's sqlite3: the file as any lab tool reads it). */
function sql(query) {
  const script = 'import json,sqlite3,sys; c=sqlite3.connect(sys.argv[1]); print(json.dumps([list(r) for r in c.execute(sys.argv[2])]))';
  const run = spawnSync('python3', ['-c', script, DB, query], { encoding: 'utf8' });
  assert.equal(run.status, 0, run.stderr);
  return JSON.parse(run.stdout);
}

/** Plays a task as the participant whose token this is; resolves with the bot's output. */
function playTask(token, participant, task, condition, seed) {
  return new Promise((resolve, reject) => {
    const child = spawn(CLIENT, ['bot', '--url', `ws://${server.host}:${server.port}/ws`, '--task', task,
      '--condition', condition, '--token', token, '--participant', participant, '--seed', String(seed)], { stdio: ['ignore', 'pipe', 'pipe'] });
    let out = '';
    child.stdout.on('data', (c) => { out += c; });
    child.stderr.on('data', (c) => { out += c; });
    child.on('exit', (code) => (code === 0 ? resolve(out) : reject(new Error(`bot ${participant} ${task} ${condition} exited ${code}:\n${out}`))));
  });
}

/** Scripted answers: TouchWalker rated higher than the joystick, varied per participant. */
function demographics(i) {
  return {
    age: 21 + i * 3, gender: ['woman', 'man', 'non-binary', 'woman', 'man', 'prefer not to say'][i % 6],
    dominant_hand: i % 4 === 3 ? 'left' : 'right', vj_familiarity: [1, 4, 2, 5, 3, 4][i % 6], hand_length_cm: 17 + 0.4 * i,
  };
}
function postTask(form, i, condition) {
  const base = { embodiment: [5, 3], enjoyment: [6, 4], immersion: [5, 4] };
  const answers = {};
  form.items.forEach((item, k) => {
    const centre = base[item.section][condition === 'touchwalker' ? 0 : 1];
    // The two conditions vary differently, so the TW − VJ differences vary across participants.
    const spread = condition === 'touchwalker' ? (i * 7 + k * 3) % 3 : (i * 2 + k) % 3;
    answers[item.id] = Math.min(7, Math.max(1, centre + spread - 1));
  });
  return answers;
}

/** The participant's current step from their own API. */
async function current(token) {
  const { me } = await ok('me', { token });
  return me.steps[me.current] ?? null;
}

async function finish(token, step) {
  return ok('me/step', { token, method: 'POST', body: { done: step.index } });
}

/**
 * Clicks a dashboard button until `probe` holds: a row the live stream rebuilds at the moment of
 * a click can swallow it.
 */
async function clickUntil(selector, probe, what) {
  const { page } = experimenter;
  for (let attempt = 0; ; attempt++) {
    await page.click(selector);
    try {
      await waitFor(page, probe, what, 3000);
      return;
    } catch (e) {
      if (attempt >= 4) throw e;
    }
  }
}

/** A bot participant's whole study; returns what it played. */
async function runParticipant(p, i, info) {
  const token = new URL(p.join, base).searchParams.get('token');
  const played = [];
  for (;;) {
    const step = await current(token);
    if (!step) break;
    if (step.kind === 'consent' || step.kind === 'thanks') {
      await finish(token, step);
    } else if (step.kind === 'form') {
      const form = info.forms.find((f) => f.id === step.reference);
      const answers = step.reference === 'demographics' ? demographics(i) : postTask(form, i, step.condition);
      await ok('me/answers', { token, method: 'POST', body: { form: form.id, answers } });
      await finish(token, step);
    } else if (step.kind === 'tutorial' || step.kind === 'task') {
      if (step.kind === 'tutorial' && step.condition === 'touchwalker') {
        await ok('me/region', { token, method: 'POST', body: { scale: info.region_sizes[i % info.region_sizes.length] } });
      }
      await playTask(token, p.participant, step.reference, step.condition, i + 1);
      played.push(`${step.condition}:${step.reference}`);
      await finish(token, step);
    } else if (step.kind === 'interview') {
      // The experimenter ends the interview from the dashboard.
      const refused = await call('me/step', { token, method: 'POST', body: { done: step.index } });
      assert.equal(refused.status, 409, 'a participant cannot end the interview');
      await clickUntil(`tr[data-participant="${p.participant}"] button:text("Advance")`,
        `window.dashboard.state().participants.find((x) => x.participant === ${JSON.stringify(p.participant)})?.current > ${step.index}`,
        `${p.participant} past the interview`);
    }
  }
  return played;
}

/** The directory holding the analysis package (touchwalker_study), if the tree has one. */
function analysisPath() {
  const found = [];
  const walk = (dir, depth) => {
    if (depth > 4) return;
    for (const entry of fs.readdirSync(dir, { withFileTypes: true })) {
      if (!entry.isDirectory() || ['node_modules', 'target', 'build', '.git', '.ort'].includes(entry.name)) continue;
      const full = path.join(dir, entry.name);
      if (entry.name === 'touchwalker_study' && fs.existsSync(path.join(full, '__init__.py'))) found.push(dir);
      else walk(full, depth + 1);
    }
  };
  walk(REPO, 0);
  const env = { ...process.env, PYTHONPATH: [...found, process.env.PYTHONPATH].filter(Boolean).join(path.delimiter) };
  const probe = spawnSync('python3', ['-c', 'import touchwalker_study'], { env, encoding: 'utf8' });
  return probe.status === 0 ? env : null;
}

describe('a study run by machine', { timeout: 300_000 }, () => {
  const tokens = {};
  let participants = [];

  before(async () => {
    server = await startServer({
      env: {
        TOUCHWALKER_STUDY: 'studies/example.toml', TOUCHWALKER_RECORD: DB, TOUCHWALKER_ADMIN_TOKEN: ADMIN_TOKEN,
        // The access test tries many wrong tokens from this one address on purpose.
        TOUCHWALKER_MAX_FAILED_TOKENS_PER_MINUTE: '1000',
      },
    });
    base = `http://${server.host}:${server.port}`;
    experimenter = await startBrowser({ viewport: { width: 1440, height: 960 } });
    // The experimenter says yes to the dashboard's questions (Advance asks first).
    experimenter.page.on('dialog', (dialog) => dialog.accept());
  });

  after(async () => {
    await experimenter?.close();
    await server?.stop();
    fs.rmSync(work, { recursive: true, force: true });
  });

  it('the experimenter opens the dashboard with the admin token and creates participants', async () => {
    const { page } = experimenter;
    await page.goto(`${base}/study/`);
    await waitFor(page, "!document.getElementById('login').hidden", 'the dashboard to ask for the admin token');
    await page.fill('#admin-token', ADMIN_TOKEN);
    await page.click('#login button');
    await waitFor(page, 'window.dashboard.state().loaded && window.dashboard.state().streamOpen', 'the dashboard and its live stream');
    for (let i = 0; i < BOT_PARTICIPANTS; i++) {
      await page.click('#create');
      await waitFor(page, `window.dashboard.state().participants.length === ${i + 1}`, `participant ${i + 1}`);
    }
    participants = await page.evaluate(() => window.dashboard.state().participants);
    assert.deepEqual(participants.map((p) => p.participant), ['P01', 'P02', 'P03', 'P04', 'P05', 'P06']);
    // Counterbalanced by creation order: TW-first and VJ-first alternate.
    participants.forEach((p, i) => assert.deepEqual(p.order, i % 2 === 0 ? ['touchwalker', 'joystick'] : ['joystick', 'touchwalker'], p.participant));
    for (const p of participants) tokens[p.participant] = new URL(p.join, base).searchParams.get('token');
    assert.equal(new Set(Object.values(tokens)).size, BOT_PARTICIPANTS, 'each participant has a token of their own');
    assert.equal(await page.locator('#participants img.qr').count(), BOT_PARTICIPANTS, 'a QR code of each join link');
    // Opened as 127.0.0.1, the dashboard says tablets need another address; given one, the links use it.
    assert.match(await page.textContent('#join-hint'), /localhost/);
    await page.fill('#join-base', 'http://lab-pc:8620');
    await page.press('#join-base', 'Enter');
    await waitFor(page, `[...document.querySelectorAll('#participants a.join')].every((a) => a.href.startsWith('http://lab-pc:8620/?study='))`, 'join links for lab-pc');
    assert.equal(await page.textContent('#join-hint'), '');
    await page.fill('#join-base', base);
    await page.press('#join-base', 'Enter');
    assert.deepEqual(sql('SELECT participant, order_json FROM study_participants ORDER BY participant').map((r) => r[0]), participants.map((p) => p.participant));
  });

  it('bot participants join with their links and run both conditions in their orders; the dashboard follows them', async () => {
    const { page } = experimenter;
    const info = (await ok('me', { token: tokens.P01 })).study;
    for (const p of participants) {
      const waiting = await call('me/step', { token: tokens[p.participant], method: 'POST', body: { done: 0 } });
      assert.equal(waiting.status, 409, 'not before the experimenter starts them');
      await clickUntil(`tr[data-participant="${p.participant}"] button:text("Start")`,
        `window.dashboard.state().participants.find((x) => x.participant === ${JSON.stringify(p.participant)})?.status === 'running'`,
        `${p.participant} started`);
    }
    // While the first runs, the dashboard shows its live session.
    const watched = waitFor(page, `window.dashboard.state().sessions.some((s) => s.participant === 'P01' && s.frames > 30 && s.stage)`, 'P01 live on the dashboard', 120_000)
      .then(async () => {
        const s = await page.evaluate(() => window.dashboard.state().sessions.find((x) => x.participant === 'P01'));
        await page.evaluate((id) => window.dashboard.select(id), s.session_id);
        await docScreenshot(page, 'study-dashboard');
        return s;
      });
    const started = Date.now();
    const played = [];
    // Three at a time (a 2-core machine).
    for (let k = 0; k < participants.length; k += 3) {
      played.push(...(await Promise.all(participants.slice(k, k + 3).map((p, j) => runParticipant(p, k + j, info)))));
    }
    const live = await watched;
    assert.ok(live.latency_p50_ms !== null && live.pose_rate_hz > 0, JSON.stringify(live));
    console.log(`# ${participants.length} bot participants, both conditions: ${((Date.now() - started) / 1000).toFixed(1)} s`);
    participants.forEach((p, i) => {
      const [first, second] = p.order;
      assert.deepEqual(played[i], [`${first}:tutorial`, `${first}:t1`, `${first}:t2`, `${second}:tutorial`, `${second}:t1`, `${second}:t2`], p.participant);
    });
    await waitFor(page, "window.dashboard.state().participants.every((p) => p.status === 'done')", 'every participant done');
  });

  it('the recording holds every participant, answer, step and task session', async () => {
    const answers = sql("SELECT participant, form, condition, item, section, value FROM study_answers ORDER BY participant, form, condition, item");
    assert.equal(answers.length, BOT_PARTICIPANTS * (5 + 2 * 11));
    const demo = answers.filter((a) => a[1] === 'demographics');
    assert.ok(demo.every((a) => a[2] === null && a[4] === null), 'demographics: no condition, no section');
    assert.deepEqual(demo.filter((a) => a[0] === 'P02').map((a) => [a[3], a[5]]).sort(),
      Object.entries(demographics(1)).map(([k, v]) => [k, String(v)]).sort());
    const post = answers.filter((a) => a[1] === 'post_task');
    assert.deepEqual([...new Set(post.map((a) => a[4]))].sort(), ['embodiment', 'enjoyment', 'immersion']);
    assert.deepEqual([...new Set(post.map((a) => a[2]))].sort(), ['joystick', 'touchwalker']);
    const steps = sql('SELECT participant, step_index, kind, condition, ref, started_ms, ended_ms FROM study_steps ORDER BY participant, step_index');
    assert.equal(steps.length, BOT_PARTICIPANTS * 12);
    assert.ok(steps.every((s) => s[5] !== null && s[6] !== null && s[6] >= s[5]), 'every step started and ended');
    const p02 = steps.filter((s) => s[0] === 'P02').map((s) => `${s[2]}:${s[3] ?? ''}:${s[4] ?? ''}`);
    assert.deepEqual(p02.slice(2, 6), ['tutorial:joystick:tutorial', 'task:joystick:t1', 'task:joystick:t2', 'form:joystick:post_task']);
    const scales = sql('SELECT participant, region_scale FROM study_participants ORDER BY participant');
    assert.ok(scales.every((r) => r[1] >= 0.5 && r[1] <= 1.5), JSON.stringify(scales));
    // The task sessions: each participant's, in both conditions, with every stage's metrics.
    const stageEnds = sql("SELECT s.participant, s.condition, COUNT(*) FROM events e JOIN sessions s ON s.session_id = e.session_id WHERE e.kind = 'mark' AND e.label = 'task:stage_end' GROUP BY s.participant, s.condition ORDER BY 1, 2");
    assert.deepEqual(stageEnds, participants.flatMap((p) => [[p.participant, 'joystick', 9], [p.participant, 'touchwalker', 9]]));
    // The dashboard's downloads: the answers as CSV and a session's export.
    const csv = await fetch(`${base}/study/api/answers.csv`, { headers: { Authorization: `Bearer ${ADMIN_TOKEN}` } });
    assert.equal(csv.status, 200);
    assert.equal((await csv.text()).trim().split('\n').length, 1 + answers.length);
    const sessionId = sql("SELECT session_id FROM sessions WHERE participant = 'P01' LIMIT 1")[0][0];
    const bvh = await fetch(`${base}/study/api/recordings/${sessionId}/bvh`, { headers: { Authorization: `Bearer ${ADMIN_TOKEN}` } });
    assert.equal(bvh.status, 200);
    assert.match((await bvh.text()).slice(0, 20), /^HIERARCHY/);
  });

  it('the analysis writes its report from the recording', async (t) => {
    const env = analysisPath();
    if (!env) {
      t.skip('the analysis package touchwalker_study is not in this tree (issue 18 item 4 is built on its own branch): not run');
      return;
    }
    // Kept after the run, to be read.
    const out = path.join(ARTIFACTS, 'study-report');
    fs.rmSync(out, { recursive: true, force: true });
    const run = spawnSync('python3', ['-m', 'touchwalker_study', 'analyze', DB, '--out', out], { env, encoding: 'utf8', timeout: 240_000 });
    assert.equal(run.status, 0, `${run.stdout}\n${run.stderr}`);
    const files = fs.readdirSync(out, { recursive: true }).map(String);
    assert.ok(files.some((f) => /report\.(md|html)$/.test(f)), `a report in ${files.join(', ')}`);
    assert.ok(files.some((f) => /\.(png|svg)$/.test(f)), `figures in ${files.join(', ')}`);
    // Its statistics against SciPy computed directly on this recording's tables, by the analysis
    // branch's independent check (tests/study/independent.py), where the tree has it.
    const independent = path.join(REPO, 'tests/study/independent.py');
    if (!fs.existsSync(independent)) {
      t.diagnostic('tests/study/independent.py is not in this tree: the report was not checked against SciPy');
      return;
    }
    const check = [
      'import json, sqlite3, sys', 'from pathlib import Path', `sys.path.insert(0, ${JSON.stringify(path.dirname(independent))})`,
      'from independent import check_agrees, check_report_files, expected_stats',
      'db, out = sys.argv[1], Path(sys.argv[2])',
      'results = json.loads((out / "results.json").read_text())',
      'report = check_report_files(out, results)',
      'expected = expected_stats(lambda sql: sqlite3.connect(db).execute(sql).fetchall())',
      'print(check_agrees(results, report, expected))',
    ].join('\n');
    const agreed = spawnSync('python3', ['-c', check, DB, out], { env, encoding: 'utf8', timeout: 120_000 });
    assert.equal(agreed.status, 0, `${agreed.stdout}\n${agreed.stderr}`);
    const checked = Number(agreed.stdout.trim().split('\n').pop());
    assert.ok(checked >= 9 + 1, `only ${checked} statistics agreed with SciPy`);
    console.log(`# the report's statistics agree with SciPy on the recording: ${checked} checked`);
  });

  it('a participant in the browser: consent, the form one item per screen, the region size, the questionnaire, thanks', async () => {
    const created = await ok('participants', { token: ADMIN_TOKEN, method: 'POST', body: { label: 'B01' } });
    const participant = await startBrowser();
    const { page } = participant;
    try {
      await page.goto(new URL(created.join, base).href);
      const study = () => page.evaluate(() => window.touchwalker.study.state());
      await waitThrough(page, "window.touchwalker?.study?.state().screen === 'waiting'", 'the waiting screen', 30_000);
      assert.ok(!page.url().includes('token='), `the token left the address bar: ${page.url()}`);
      await ok('participants/B01/start', { token: ADMIN_TOKEN, method: 'POST' });
      await waitThrough(page, "window.touchwalker.study.state().screen === 'consent'", 'the consent screen');
      // The study file's wrapped lines are one paragraph: no hard line breaks on screen.
      const paragraphs = await page.$$eval('#study p', (ps) => ps.map((p) => p.textContent));
      assert.ok(paragraphs.length >= 1 && paragraphs.every((p) => !p.includes('\n')), JSON.stringify(paragraphs));
      await docScreenshot(page, 'study-consent');
      await page.click('#study button:text("I agree")');
      await waitThrough(page, "window.touchwalker.study.state().item === 'age'", 'the first question');
      await page.fill('#study input', '34');
      await page.click('#study button:text("Next")');
      await waitThrough(page, "window.touchwalker.study.state().item === 'gender'", 'the second question');
      await docScreenshot(page, 'study-demographics');
      await page.click('#study button:text("woman")');
      await waitThrough(page, "window.touchwalker.study.state().item === 'dominant_hand'", 'dominant hand');
      await page.click('#study button:text("right")');
      await waitThrough(page, "window.touchwalker.study.state().item === 'vj_familiarity'", 'familiarity');
      await page.fill('#study input', '9');
      await page.click('#study button:text("Next")');
      await waitThrough(page, "window.touchwalker.study.state().error.includes('outside')", 'an out-of-range answer refused');
      // In plain words, and the entry stays in its field to be corrected.
      assert.equal((await study()).error, '9 is outside the range here: please enter a whole number from 1 to 5.');
      assert.equal(await page.inputValue('#study input'), '9');
      await page.fill('#study input', '3');
      await page.click('#study button:text("Next")');
      await waitThrough(page, "window.touchwalker.study.state().item === 'hand_length_cm'", 'hand length');
      // Back shows the answer given: the typed number in its field, the chosen button outlined.
      await page.click('#study button:text("Back")');
      await waitThrough(page, "window.touchwalker.study.state().item === 'vj_familiarity'", 'back at familiarity');
      assert.equal(await page.inputValue('#study input'), '3');
      await page.click('#study button:text("Back")');
      await waitThrough(page, "window.touchwalker.study.state().item === 'dominant_hand'", 'back at the hand');
      assert.equal(await page.getAttribute('#study button:text-is("right")', 'aria-pressed'), 'true');
      await page.click('#study button:text-is("right")');
      await waitThrough(page, "window.touchwalker.study.state().item === 'vj_familiarity'", 'familiarity again');
      await page.click('#study button:text("Next")');
      await waitThrough(page, "window.touchwalker.study.state().item === 'hand_length_cm'", 'hand length');
      await page.fill('#study input', '18.5');
      await page.click('#study button:text("Next")');
      // The tutorial of B01's first condition (B01 is the 7th: TouchWalker first), in a session of its own.
      await waitThrough(page, "window.touchwalker.study.state().screen === 'tutorial'", 'the tutorial step', 20_000);
      await waitThrough(page, 'window.touchwalker.state().connected', 'the tutorial session', 30_000);
      await page.click('#study button:text("Begin")');
      await waitThrough(page, "window.touchwalker.tasks.state().card?.includes('touch-region size')", 'the region-size choice');
      await docScreenshot(page, 'study-region-size');
      await page.click('.task-card button:text("×1.25")');
      await waitThrough(page, "window.touchwalker.tasks.state().card?.includes('Start')", 'the first stage card');
      const live = await ok('state', { token: ADMIN_TOKEN });
      const session = live.sessions.find((s) => s.participant === 'B01' && !s.ended_ms);
      assert.equal(session?.condition, 'touchwalker', JSON.stringify(live.sessions.filter((s) => s.participant === 'B01')));
      assert.equal(sql("SELECT region_scale FROM study_participants WHERE participant = 'B01'")[0][0], 1.25);
      // The experimenter moves B01 on past the tasks (a person would play them) to the questionnaire.
      for (let k = 0; k < 3; k++) await ok('participants/B01/advance', { token: ADMIN_TOKEN, method: 'POST' });
      await waitThrough(page, "window.touchwalker?.study?.state().item === 'emb1'", 'the questionnaire', 20_000);
      assert.equal((await study()).step.condition, 'touchwalker');
      await docScreenshot(page, 'study-questionnaire');
      for (let k = 0; k < 11; k++) {
        const item = (await study()).item;
        await page.click(`#study .likert button:text("${1 + (k % 7)}")`);
        await waitThrough(page, `window.touchwalker.study.state().item !== ${JSON.stringify(item)}`, `past ${item}`);
      }
      await waitThrough(page, "window.touchwalker?.study?.state().screen === 'tutorial'", 'the second condition', 20_000);
      assert.equal((await study()).step.condition, 'joystick');
      const answers = sql("SELECT form, COALESCE(condition, ''), item, value FROM study_answers WHERE participant = 'B01' ORDER BY form, item");
      assert.equal(answers.length, 5 + 11);
      assert.deepEqual(answers.find((a) => a[2] === 'vj_familiarity'), ['demographics', '', 'vj_familiarity', '3']);
      assert.deepEqual(answers.find((a) => a[2] === 'emb1'), ['post_task', 'touchwalker', 'emb1', '1']);
      // Pause: the participant sees it; resume; then on to the interview and the end.
      await ok('participants/B01/pause', { token: ADMIN_TOKEN, method: 'POST' });
      await waitThrough(page, "window.touchwalker.study.state().screen === 'paused'", 'the pause');
      await ok('participants/B01/resume', { token: ADMIN_TOKEN, method: 'POST' });
      for (let k = 0; k < 4; k++) await ok('participants/B01/advance', { token: ADMIN_TOKEN, method: 'POST' });
      await waitThrough(page, "window.touchwalker?.study?.state().screen === 'interview'", 'the interview', 20_000);
      await ok('participants/B01/advance', { token: ADMIN_TOKEN, method: 'POST' });
      await waitThrough(page, "window.touchwalker.study.state().screen === 'thanks'", 'the thank-you screen');
      await page.click('#study button:text("Finish")');
      await waitThrough(page, "window.touchwalker.study.state().status === 'done'", 'done');
      await docScreenshot(page, 'study-thanks');
      // The one refused answer (9 on a 1-5 scale) is the only failed request.
      const errors = participant.errors.filter((e) => !/status of 400/.test(e));
      assert.equal(participant.errors.length - errors.length, 1, participant.errors.join('\n'));
      assert.deepEqual(errors, [], 'no page errors');
    } finally {
      await participant.close();
    }
  });

  it('access: a participant token opens only its own data and never the dashboard; no token, no data', async () => {
    const mine = tokens.P01;
    for (const route of ['state', 'participants', 'answers.csv', 'recordings', 'stream']) {
      assert.equal((await call(route, { token: mine })).status, 401, `${route} with a participant token`);
      assert.equal((await call(route)).status, 401, `${route} without a token`);
    }
    for (const route of ['participants/P02/advance', 'participants/P02/notes', 'end']) {
      assert.equal((await call(route, { token: mine, method: 'POST', body: { notes: 'x' } })).status, 401, route);
    }
    const metrics = await fetch(`${base}/metrics`, { headers: { Authorization: `Bearer ${mine}` } });
    assert.equal(metrics.status, 401, '/metrics with a participant token');
    for (const route of ['me', 'me/answers', 'me/step', 'me/region']) {
      const method = route === 'me' ? 'GET' : 'POST';
      assert.equal((await call(route, { method, body: {} })).status, 401, `${route} without a token`);
      assert.equal((await call(route, { token: ADMIN_TOKEN, method, body: {} })).status, 401, `${route} with the admin token`);
    }
    const me = await ok('me', { token: mine });
    assert.equal(me.me.participant, 'P01');
    assert.ok(!JSON.stringify(me).includes(tokens.P02) && me.me.join === undefined && me.me.notes === undefined, 'nothing of another participant, no links, no notes');
    // A participant token opens sessions under its own label only.
    const other = await playTask(mine, 'P02', 'tutorial-2', 'touchwalker', 1).then(() => 'accepted', (e) => e.message);
    assert.match(other, /participant token is for participant `P01`/);
  });

  it('ending the study voids every participant link; no token ever reached the log', async () => {
    await ok('end', { token: ADMIN_TOKEN, method: 'POST' });
    const r = await call('me', { token: tokens.P03 });
    assert.equal(r.status, 410, 'a void link is told apart from an unknown one');
    assert.match(r.text, /ended.*new link/);
    const refused = await playTask(tokens.P03, 'P03', 'tutorial-2', 'touchwalker', 1).then(() => 'accepted', (e) => e.message);
    assert.match(refused, /bad_token|token/);
    await server.stop();
    const log = server.log();
    assert.ok(log.includes('study participant created'), 'the log has the study in it');
    for (const token of [ADMIN_TOKEN, ...Object.values(tokens)]) assert.ok(!log.includes(token), 'a token in the log');
  });
});
