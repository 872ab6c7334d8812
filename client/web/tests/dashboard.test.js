// The experimenter's dashboard in headless Chromium against the real server, recording to SQLite:
// the Recordings table lists each recorded session (a participant page's finger walk and a bot's
// joystick session) with its participant and condition, and its BVH, CSV and JSONL buttons
// download the session's export; Advance asks before it moves a participant on; and a dashboard
// reached through a proxy on a server without an admin token shows the server's refusal and the
// token field instead of an empty "connecting…" page.
import assert from 'node:assert/strict';
import { spawnSync } from 'node:child_process';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';
import { after, before, describe, it } from 'node:test';
import { REPO, startBrowser, startServer, touchSteps, waitFor } from './harness.js';

const ADMIN_TOKEN = 'admin-token-for-the-dashboard-test-7';
const CLIENT = path.join(process.env.CARGO_TARGET_DIR ? path.resolve(REPO, process.env.CARGO_TARGET_DIR) : path.join(REPO, 'target'), 'release/touchwalker-client');
const work = fs.mkdtempSync(path.join(os.tmpdir(), 'touchwalker-dashboard-'));

describe('the dashboard', { timeout: 240_000 }, () => {
  let server;
  let browser;
  let base;
  before(async () => {
    server = await startServer({
      env: { TOUCHWALKER_STUDY: 'studies/example.toml', TOUCHWALKER_RECORD: path.join(work, 'rec.db'), TOUCHWALKER_ADMIN_TOKEN: ADMIN_TOKEN },
    });
    base = `http://${server.host}:${server.port}`;
    browser = await startBrowser({ viewport: { width: 1440, height: 960 } });
  });
  after(async () => {
    await browser?.close();
    await server?.stop();
    fs.rmSync(work, { recursive: true, force: true });
  });

  it('lists each recorded session with working BVH, CSV and JSONL downloads', async () => {
    // Two sessions: a page's finger walk, and a bot's joystick task session under a participant.
    const walker = await startBrowser();
    try {
      await walker.page.goto(`${base}/?participant=W01`);
      await waitFor(walker.page, () => window.touchwalker?.state().connected, 'the walker session', 30_000);
      await touchSteps(walker);
      await waitFor(walker.page, () => window.touchwalker.state().tick > 30, 'poses of the walk', 30_000);
    } finally {
      await walker.close();
    }
    const admin = { Authorization: `Bearer ${ADMIN_TOKEN}`, 'Content-Type': 'application/json' };
    const created = await (await fetch(`${base}/study/api/participants`, { method: 'POST', headers: admin, body: '{"label":"B07"}' })).json();
    const token = new URL(created.join, base).searchParams.get('token');
    const bot = spawnSync(CLIENT, ['bot', '--url', `ws://${server.host}:${server.port}/ws`, '--task', 'tutorial-2', '--condition', 'joystick',
      '--token', token, '--participant', 'B07', '--seed', '3'], { encoding: 'utf8', timeout: 120_000 });
    assert.equal(bot.status, 0, `${bot.stdout}\n${bot.stderr}`);

    const { page } = browser;
    await page.goto(`${base}/study/#admin=${ADMIN_TOKEN}`);
    await waitFor(page, 'window.dashboard?.state().loaded', 'the dashboard');
    await page.click('#refresh-recordings');
    await waitFor(page, "document.querySelectorAll('#recordings tbody tr').length >= 2", 'two recordings listed', 15_000);
    const rows = await page.$$eval('#recordings tbody tr', (trs) => trs.map((tr) => [...tr.cells].map((c) => c.textContent)));
    const byParticipant = Object.fromEntries(rows.map((r) => [r[1], r]));
    assert.ok(byParticipant.W01 && byParticipant.B07, JSON.stringify(rows));
    assert.equal(byParticipant.W01[2], 'TW');
    assert.equal(byParticipant.B07[2], 'VJ');
    for (const row of [byParticipant.W01, byParticipant.B07]) {
      assert.match(row[0], /^[0-9a-f-]{8,}/, `a session id: ${row}`);
      assert.ok(Number(row[3]) > 0, `frames recorded: ${row}`);
      assert.equal(row[6], 'bvhcsvjsonl', 'the three download buttons');
    }
    const session = byParticipant.B07[0];
    const downloaded = {};
    for (const format of ['bvh', 'csv', 'jsonl']) {
      const [download] = await Promise.all([
        page.waitForEvent('download'),
        page.click(`#recordings tr[data-session="${session}"] button:text-is("${format}")`),
      ]);
      assert.equal(download.suggestedFilename(), `${session}.${format}`);
      const file = path.join(work, download.suggestedFilename());
      await download.saveAs(file);
      downloaded[format] = fs.readFileSync(file, 'utf8');
    }
    assert.match(downloaded.bvh, /^HIERARCHY/);
    assert.match(downloaded.bvh, /MOTION\nFrames: [1-9]/);
    const csvLines = downloaded.csv.trim().split('\n');
    assert.ok(csvLines.length > 10 && csvLines[0].includes(','), downloaded.csv.slice(0, 200));
    const jsonl = downloaded.jsonl.trim().split('\n').map((line) => JSON.parse(line));
    assert.ok(jsonl.length > 10, `${jsonl.length} JSONL lines`);
    assert.equal(await page.textContent('#error'), '', 'no error shown');
    assert.deepEqual(browser.errors, []);
  });

  it('asks before Advance moves a participant on', async () => {
    const { page } = browser;
    const label = (await page.evaluate(() => window.dashboard.state().participants))[0].participant;
    await fetch(`${base}/study/api/participants/${label}/start`, { method: 'POST', headers: { Authorization: `Bearer ${ADMIN_TOKEN}` } });
    await waitFor(page, `window.dashboard.state().participants[0].status === 'running'`, 'the participant running');
    const current = (await page.evaluate(() => window.dashboard.state().participants))[0].current;
    const asked = [];
    page.once('dialog', (d) => { asked.push(d.message()); d.dismiss(); });
    await page.click(`tr[data-participant="${label}"] button:text-is("Advance")`);
    await waitFor(page, () => true, 'a moment');
    assert.equal(asked.length, 1, 'a confirmation');
    assert.match(asked[0], new RegExp(`${label}.*next step`));
    assert.equal((await page.evaluate(() => window.dashboard.state().participants))[0].current, current, 'declined: not moved on');
    page.once('dialog', (d) => d.accept());
    await page.click(`tr[data-participant="${label}"] button:text-is("Advance")`);
    await waitFor(page, `window.dashboard.state().participants[0].current === ${current + 1}`, 'accepted: moved on');
  });

  it('behind a proxy with no admin token set, shows the server\'s refusal and the token field', async () => {
    const open = await startServer({ env: { TOUCHWALKER_STUDY: 'studies/example.toml', TOUCHWALKER_RECORD: path.join(work, 'open.db') } });
    const proxied = await startBrowser();
    try {
      // What a reverse proxy the server does not trust adds: the request is not "this machine".
      await proxied.page.setExtraHTTPHeaders({ 'X-Forwarded-For': '198.51.100.7' });
      await proxied.page.goto(`http://${open.host}:${open.port}/study/`);
      await waitFor(proxied.page, "!document.getElementById('login').hidden", 'the token field', 15_000);
      const error = await proxied.page.textContent('#error');
      assert.match(error, /admin_token/, `the server's reason: ${error}`);
      assert.equal(await proxied.page.isVisible('#admin-token'), true);
      assert.doesNotMatch(await proxied.page.textContent('#live-state'), /connecting/);
    } finally {
      await proxied.close();
      await open.stop();
    }
  });
});
