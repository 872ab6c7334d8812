// Scale-out in the browser (docs/deploy.md): two real servers sharing a throwaway PostgreSQL for
// session state, the page behind a TCP proxy that stands in for the load balancer. The page's
// server drains (POST /admin/drain): the page gets close 4011, reconnects at once — through the
// proxy, now to the other server — and the walk goes on in the same session, said so as a resume.
import assert from 'node:assert/strict';
import { execFileSync } from 'node:child_process';
import fs from 'node:fs';
import net from 'node:net';
import os from 'node:os';
import path from 'node:path';
import { after, before, describe, it } from 'node:test';
import { startBrowser, startProxy, startServer, touchSteps, waitFor } from './harness.js';

const state = (page) => page.evaluate(() => window.touchwalker.state());

/** A free loopback port. */
const freePort = () => new Promise((resolve) => {
  const server = net.createServer().listen(0, '127.0.0.1', () => {
    const { port } = server.address();
    server.close(() => resolve(port));
  });
});

/** TOUCHWALKER_TEST_POSTGRES, or a temporary cluster as scripts/with-postgres.sh makes one. */
async function startPostgres() {
  if (process.env.TOUCHWALKER_TEST_POSTGRES) return { url: process.env.TOUCHWALKER_TEST_POSTGRES, stop() {} };
  const versions = fs.readdirSync('/usr/lib/postgresql').sort((a, b) => Number(a) - Number(b));
  const bin = path.join('/usr/lib/postgresql', versions.at(-1), 'bin');
  const dir = fs.mkdtempSync(path.join(os.tmpdir(), 'touchwalker-web-pg.'));
  const asPg = process.getuid() === 0 ? ['runuser', '-u', 'postgres', '--'] : [];
  if (asPg.length) fs.chownSync(dir, Number(execFileSync('id', ['-u', 'postgres']).toString()), 0);
  const run = (args) => (asPg.length
    ? execFileSync(asPg[0], [...asPg.slice(1), ...args])
    : execFileSync(args[0], args.slice(1)));
  const port = await freePort();
  run([path.join(bin, 'initdb'), '-D', `${dir}/data`, '-U', 'touchwalker', '--auth=trust', '-E', 'UTF8', '--no-sync']);
  run([path.join(bin, 'pg_ctl'), '-D', `${dir}/data`, '-l', `${dir}/server.log`, '-w', '-t', '30', '-o',
    `-c listen_addresses=127.0.0.1 -p ${port} -k ${dir} -c fsync=off`, 'start']);
  return {
    url: `postgres://touchwalker@127.0.0.1:${port}/postgres`,
    stop() {
      try { run([path.join(bin, 'pg_ctl'), '-D', `${dir}/data`, '-m', 'fast', '-w', 'stop']); } catch { /* gone */ }
      fs.rmSync(dir, { recursive: true, force: true });
    },
  };
}

describe('a drained server in Chromium', () => {
  let postgres;
  let servers = [];
  let proxy;
  let browser;

  before(async () => {
    postgres = await startPostgres();
    const env = (name) => ({ TOUCHWALKER_CLUSTER: postgres.url, TOUCHWALKER_INSTANCE: name, TOUCHWALKER_RECORD: 'off' });
    servers = [await startServer({ env: env('web-a') }), await startServer({ env: env('web-b') })];
    proxy = await startProxy(servers[0]);
    browser = await startBrowser();
    await browser.page.goto(proxy.url);
    await waitFor(browser.page, () => window.touchwalker?.state().connected, 'the first session', 20_000);
  });

  after(async () => {
    await browser?.close();
    await proxy?.close();
    for (const server of servers) await server.stop();
    postgres?.stop();
  });

  it('moves the session to the other server at once and says it resumed', async () => {
    const { page } = browser;
    await touchSteps(browser);
    const before = await state(page);
    // The load balancer sends new connections to the other server; the page's server drains.
    proxy.retarget(servers[1]);
    const [a] = servers;
    const answer = await fetch(`http://${a.host}:${a.port}/admin/drain`, { method: 'POST' });
    assert.equal(answer.status, 202);
    const back = await waitFor(page, () => {
      const s = window.touchwalker.state();
      return s.connected && s.resumes > 0 ? s : null;
    }, 'the session resumed on the other server', 10_000);
    assert.equal(back.session_id, before.session_id, 'the same session');
    assert.equal(back.notice, 'resumed');
    assert.match(back.banner, /reconnected/i);
    assert.equal(back.new_sessions ?? 1, before.new_sessions ?? 1, 'no new session');
    await touchSteps(browser);
    assert.equal((await state(page)).session_id, before.session_id);
    assert.deepEqual(browser.errors.filter((e) => !/WebSocket|ERR_|net::/.test(e)), []);
  });
});
