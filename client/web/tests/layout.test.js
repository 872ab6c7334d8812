// The layout on every screen a lab hands out, in headless Chromium against the real server:
// tablets and phones in both orientations (1280x800, 800x1280, 844x390, 390x844), each with a
// desktop and an Android user agent. On each: the region and the stick lie on screen, below the
// top bar, and no control overlaps the region; the region has the same size whatever the user
// agent says; the settings open with a real tap and their buttons are reachable; the calibration
// replaces the settings panel (never over it). Then the bank-card calibration: the region's side
// is 4.25 cm (×scale) of the calibrated centimetres. Screenshots go to build/test-artifacts/web/
// (and docs/images/ with TOUCHWALKER_UPDATE_DOC_IMAGES=1).
import assert from 'node:assert/strict';
import { after, before, describe, it } from 'node:test';
import { docScreenshot, startBrowser, startServer, waitFor } from './harness.js';

const VIEWPORTS = [
  { width: 1280, height: 800, name: 'tablet-landscape' },
  { width: 800, height: 1280, name: 'tablet-portrait' },
  { width: 844, height: 390, name: 'phone-landscape' },
  { width: 390, height: 844, name: 'phone-portrait' },
];
const USER_AGENTS = {
  desktop: null, // Chromium's own (Linux desktop)
  android: 'Mozilla/5.0 (Linux; Android 14; SM-X710) AppleWebKit/537.36 (KHTML, like Gecko) Chrome/131.0.0.0 Mobile Safari/537.36',
};
const CARD_WIDTH_CM = 8.56;

const overlaps = (a, b) => a.left < b.right && b.left < a.right && a.top < b.bottom && b.top < a.bottom;

/** Asserts the layout rules on the page as it is; returns the controls' rectangles. */
async function checkLayout(page, label, viewport, minRegionPx = 120) {
  const controls = await page.evaluate(() => window.touchwalker.controls());
  const region = controls.region;
  assert.ok(region, `${label}: a region`);
  for (const id of ['region', 'joystick', 'open-settings', 'fullscreen', 'hud']) {
    const r = controls[id];
    assert.ok(r, `${label}: ${id} is shown`);
    assert.ok(r.left >= 0 && r.top >= 0 && r.right <= viewport.width && r.bottom <= viewport.height, `${label}: ${id} on screen ${JSON.stringify(r)}`);
  }
  for (const [id, r] of Object.entries(controls)) {
    if (id === 'region') continue;
    assert.ok(!overlaps(region, r), `${label}: ${id} overlaps the region: ${JSON.stringify({ region, [id]: r })}`);
  }
  assert.ok(!overlaps(controls.joystick, controls['open-settings']), `${label}: the stick clear of the buttons`);
  assert.ok(region.width >= minRegionPx, `${label}: a usable region, ${region.width} px`);
  return controls;
}

describe('layouts on tablets and phones', () => {
  let server;

  before(async () => {
    server = await startServer();
  });

  after(async () => {
    await server?.stop();
  });

  for (const [agent, userAgent] of Object.entries(USER_AGENTS)) {
    it(`every viewport with the ${agent} user agent: nothing over the region, settings reachable`, async () => {
      const browser = await startBrowser({ viewport: VIEWPORTS[0], userAgent: userAgent ?? undefined });
      const { page } = browser;
      try {
        const sizes = [];
        for (const viewport of VIEWPORTS) {
          const label = `${viewport.name} ${viewport.width}x${viewport.height} ${agent}`;
          await page.setViewportSize(viewport);
          await page.goto(`http://${server.host}:${server.port}/`);
          await waitFor(page, () => window.touchwalker?.state().connected, `${label}: the session`, 20_000);
          const controls = await checkLayout(page, label, viewport);
          sizes.push(controls.region.width);
          await docScreenshot(page, `layout-${viewport.name}-${agent}`);

          // The settings open with a tap, fit the screen, and both buttons can be reached.
          await page.tap('#open-settings');
          assert.equal(await page.isVisible('#settings'), true, `${label}: the settings open`);
          const form = await page.evaluate(() => {
            const r = document.getElementById('settings').getBoundingClientRect();
            return { left: r.left, top: r.top, right: r.right, bottom: r.bottom };
          });
          assert.ok(form.left >= 0 && form.top >= 0 && form.right <= viewport.width && form.bottom <= viewport.height, `${label}: settings on screen ${JSON.stringify(form)}`);
          if (viewport.name === 'phone-landscape' || viewport.name === 'phone-portrait') await docScreenshot(page, `settings-${viewport.name}-${agent}`);
          // The calibration replaces the panel rather than covering it, and comes back to it.
          await page.locator('#calibrate').scrollIntoViewIfNeeded();
          await page.tap('#calibrate');
          assert.equal(await page.isVisible('#calibration'), true, `${label}: the calibration opens`);
          assert.equal(await page.isVisible('#settings'), false, `${label}: not over the settings`);
          await page.tap('#calibration-cancel');
          assert.equal(await page.isVisible('#settings'), true, `${label}: back to the settings`);
          await page.locator('#close-settings').scrollIntoViewIfNeeded();
          await page.tap('#close-settings');
          assert.equal(await page.isVisible('#settings'), false, `${label}: closed`);
        }
        console.log(`region sides (${agent}, uncalibrated): ${sizes.join(', ')} px`);
        // Uncalibrated, the region is 4.25 cm of the CSS reference on every device unless the
        // screen is too small for it: the user agent plays no part.
        assert.ok(sizes.every((s) => Math.abs(s - 160) <= 1), `${agent}: ${sizes}`);
        assert.deepEqual(browser.errors, []);
      } finally {
        await browser.close();
      }
    });
  }

  it('after the bank-card calibration the region is 4.25 cm × scale of the calibrated centimetres', async () => {
    const browser = await startBrowser({ viewport: { width: 1280, height: 800 }, userAgent: USER_AGENTS.android });
    const { page } = browser;
    try {
      await page.goto(`http://${server.host}:${server.port}/`);
      await waitFor(page, () => window.touchwalker?.state().connected, 'the session', 20_000);
      await page.tap('#open-settings');
      await page.tap('#calibrate');
      // A screen where a bank card measures 430 CSS px: 50.2 px per cm.
      const cardPx = 430;
      await page.evaluate((px) => {
        const slider = document.getElementById('card-width');
        slider.value = String(px);
        slider.dispatchEvent(new Event('input'));
      }, cardPx);
      const card = await page.evaluate(() => document.getElementById('card').getBoundingClientRect().width);
      assert.equal(card, cardPx, 'the card box follows the slider');
      await docScreenshot(page, 'calibration');
      await page.tap('#calibration-done');
      await page.tap('#close-settings');
      const pxPerCm = cardPx / CARD_WIDTH_CM;
      let s = await page.evaluate(() => window.touchwalker.state());
      let region = (await page.evaluate(() => window.touchwalker.controls())).region;
      assert.equal(s.calibrated, true);
      assert.ok(Math.abs(region.width - 4.25 * pxPerCm) <= 1, `region ${region.width} px, wanted ${(4.25 * pxPerCm).toFixed(1)}`);
      assert.ok(Math.abs(s.region_cm - 4.25) < 0.03, `${s.region_cm} cm`);
      // ×1.5 and ×0.5 of it.
      for (const scale of [1.5, 0.5]) {
        await page.tap('#open-settings');
        await page.fill('#settings input[name=scale]', String(scale));
        await page.tap('#settings button[type=submit]');
        s = await page.evaluate(() => window.touchwalker.state());
        region = (await page.evaluate(() => window.touchwalker.controls())).region;
        assert.ok(Math.abs(region.width - 4.25 * scale * pxPerCm) <= 1, `×${scale}: ${region.width} px`);
        assert.ok(Math.abs(s.region_cm - 4.25 * scale) < 0.03, `×${scale}: ${s.region_cm} cm`);
        await checkLayout(page, `calibrated ×${scale}`, { width: 1280, height: 800 }, 0);
        if (scale === 1.5) await docScreenshot(page, 'layout-calibrated-x1.5');
      }
      // The same calibration on a phone in landscape: a ×1.5 region that does not fit shrinks
      // (and says so) rather than running under the top bar.
      await page.tap('#open-settings');
      await page.fill('#settings input[name=scale]', '1.5');
      await page.tap('#settings button[type=submit]');
      await page.setViewportSize({ width: 844, height: 390 });
      await page.waitForFunction(() => window.touchwalker.state().region_clamped);
      await checkLayout(page, 'phone landscape, calibrated ×1.5', { width: 844, height: 390 });
    } finally {
      await browser.close();
    }
  });
});
