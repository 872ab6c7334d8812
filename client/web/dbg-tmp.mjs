import { startServer, startBrowser, startProxy, waitFor, sleep } from './tests/harness.js';
let server = await startServer();
const proxy = await startProxy(server);
const b = await startBrowser();
b.page.on('console', (m) => console.log('console', m.type(), m.text()));
try {
  await b.page.goto(proxy.url);
  await waitFor(b.page, () => window.touchwalker?.state().connected, 'connected', 20000);
  await server.stop();
  for (let i = 0; i < 4; i++) { await sleep(1000); const s = await b.page.evaluate(() => window.touchwalker.state()); console.log(s.connection, s.phase, s.banner); }
  server = await startServer();
  proxy.retarget(server);
  for (let i = 0; i < 8; i++) { await sleep(1000); const s = await b.page.evaluate(() => window.touchwalker.state()); console.log(s.connection, s.phase, s.banner); }
} finally { console.log('errors', b.errors); await b.close(); await server.stop(); await proxy.close(); }
