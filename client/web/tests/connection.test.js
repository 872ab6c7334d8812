// Every connection state the page shows, against real servers (the shipped model) behind a TCP
// proxy: a graceful stop (SIGTERM: the server's bye), a crash (SIGKILL), a restart after each (a
// new server process on the proxy), a network drop that the same server survives (resumed), and a
// refusal only a person can fix (a wrong study token: the banner offers the settings). The page
// recovers from each by itself and says what happened; it is never left dead. Screenshots go to
// build/test-artifacts/web/ (and docs/images/ with TOUCHWALKER_UPDATE_DOC_IMAGES=1).
import assert from 'node:assert/strict';
import { after, before, describe, it } from 'node:test';
import { docScreenshot, sleep, startBrowser, startProxy, startServer, touchSteps, waitFor } from './harness.js';

const state = (page) => page.evaluate(() => window.touchwalker.state());

describe('connection states in Chromium', () => {
  let server;
  let proxy;
  let browser;

  before(async () => {
    server = await startServer();
    proxy = await startProxy(server);
    browser = await startBrowser();
    await browser.page.goto(proxy.url);
    await waitFor(browser.page, () => window.touchwalker?.state().connected, 'the first session', 20_000);
  });

  after(async () => {
    await browser?.close();
    await proxy?.close();
    await server?.stop();
  });

  it('a network drop shows reconnecting, then resumes the same session and says so', async () => {
    const { page } = browser;
    await touchSteps(browser);
    const before = await state(page);
    proxy.cut();
    const lost = await waitFor(page, () => {
      const s = window.touchwalker.state();
      return s.connection === 'reconnecting' ? s : null;
    }, 'reconnecting');
    assert.match(lost.banner, /connection lost/i);
    assert.match(await page.textContent('#hud-connection'), /reconnecting/i);
    await docScreenshot(page, 'connection-reconnecting');
    await sleep(1000);
    proxy.restore();
    const back = await waitFor(page, () => {
      const s = window.touchwalker.state();
      return s.connected ? s : null;
    }, 'the resume', 15_000);
    assert.equal(back.session_id, before.session_id, 'the same session');
    assert.equal(back.notice, 'resumed');
    assert.match(back.banner, /reconnected/i);
    await docScreenshot(page, 'connection-resumed');
  });

  it('a graceful stop says the server is stopping, waits, and starts a new session when it is back', async () => {
    const { page } = browser;
    const before = await state(page);
    await server.stop();
    const stopped = await waitFor(page, () => {
      const s = window.touchwalker.state();
      return s.connection === 'stopped' ? s : null;
    }, 'the stopped state');
    assert.match(stopped.banner, /server is stopping/i);
    assert.match(await page.textContent('#hud-connection'), /server stopped/i);
    await docScreenshot(page, 'connection-server-stopped');
    // Still waiting after a few failed retries (the page is not dead and not "ended").
    await sleep(3000);
    assert.equal((await state(page)).connection, 'stopped');
    server = await startServer();
    proxy.retarget(server);
    const back = await waitFor(page, () => {
      const s = window.touchwalker.state();
      return s.connected ? s : null;
    }, 'a new session after the restart', 20_000);
    assert.notEqual(back.session_id, before.session_id, 'a new session');
    assert.equal(back.notice, 'new_session');
    assert.match(back.banner, /new session/i);
    assert.match(back.banner, /stopped/i, `the notice says why: ${back.banner}`);
    await docScreenshot(page, 'connection-new-session');
    // And it walks: input reaches the new session.
    await touchSteps(browser);
    await waitFor(page, () => window.touchwalker.state().input !== null, 'input in the new session');
  });

  it('a crash shows reconnecting; after the restart the server no longer has the session: a new one, said so', async () => {
    const { page } = browser;
    await touchSteps(browser);
    const before = await state(page);
    await server.kill();
    const lost = await waitFor(page, () => {
      const s = window.touchwalker.state();
      return s.connection === 'reconnecting' ? s : null;
    }, 'reconnecting after the crash');
    assert.match(lost.banner, /connection lost/i);
    await sleep(4000);
    const waiting = await state(page);
    assert.equal(waiting.connection, 'reconnecting', 'still retrying while the server is away');
    assert.equal(await page.isVisible('#banner-action'), true, 'after a few tries a "try now" button');
    await docScreenshot(page, 'connection-server-killed');
    server = await startServer();
    proxy.retarget(server);
    const back = await waitFor(page, () => {
      const s = window.touchwalker.state();
      return s.connected ? s : null;
    }, 'a session after the restart', 20_000);
    assert.notEqual(back.session_id, before.session_id);
    assert.equal(back.notice, 'new_session');
    assert.match(back.banner, /new session/i);
    assert.match(back.banner, /restarted/i, `the notice says why: ${back.banner}`);
    assert.equal(back.new_sessions, 2);
    assert.deepEqual(browser.errors.filter((e) => !/WebSocket|ERR_|net::/.test(e)), []);
  });

  it('a wrong study token ends with a message and a way to the settings', async () => {
    const guarded = await startServer({ env: { TOUCHWALKER_STUDY_TOKEN: 'lab-7f3a9c21-tablet' } });
    const other = await startBrowser();
    try {
      await other.page.goto(`http://${guarded.host}:${guarded.port}/?token=wrong-token-123`);
      const ended = await waitFor(other.page, () => {
        const s = window.touchwalker?.state();
        return s?.connection === 'ended' ? s : null;
      }, 'the refusal', 20_000);
      assert.match(ended.banner, /token/i);
      assert.equal(await other.page.textContent('#banner-action'), 'Open the settings');
      await docScreenshot(other.page, 'connection-refused');
      await other.page.tap('#banner-action');
      assert.equal(await other.page.isVisible('#settings'), true, 'the settings open');
      await other.page.fill('#settings input[name=token]', 'lab-7f3a9c21-tablet');
      await other.page.tap('#settings button[type=submit]');
      await waitFor(other.page, () => window.touchwalker.state().connected, 'the session with the right token');
    } finally {
      await other.close();
      await guarded.stop();
    }
  });
});
