// The pacing walk of bench/pacing.js: a forward finger walk in the page, each
// finger stroking the region from ahead to behind as a function of the wall clock (a 600 ms
// stance, landing again 1 s later, the other finger half a period later), as touch events
// dispatched in the page by a timer, and its distance, touch rate and half-second speeds.
import { waitFor } from '../tests/harness.js';

/** How long the walk's pose keeps coming after the fingers lift (ms): its end is read then. */
const TAIL_MS = 1500;

/**
 * In the page: the walk, touches every `intervalMs` for `durationMs`; resolves with the avatar's
 * forward position sampled on every timer tick `[[ms, z], ...]`. With `busyMs`, each tick then
 * holds the main thread for 0.6–1.4 times that long (a fixed irregular sequence), as a slow
 * page's frames do: its timers, the input timer too, wait.
 */
function walkInPage([durationMs, intervalMs, tailMs, busyMs]) {
  return new Promise((resolve) => {
    const region = document.getElementById('region');
    let down = new Map();
    const samples = [];
    const started = performance.now();
    const tick = () => {
      const now = performance.now() - started;
      samples.push([now, window.touchwalker.state().root?.[2] ?? 0]);
      const next = now < durationMs ? window.testTouches.forwardWalk(now, region, { newIdPerStroke: true }) : new Map();
      down = window.testTouches.change(down, next);
      if (busyMs > 0 && now < durationMs) {
        const until = performance.now() + busyMs * (0.6 + 0.8 * ((samples.length * 0.618034) % 1));
        while (performance.now() < until);
      }
      if (now >= durationMs + tailMs) resolve(samples);
      else setTimeout(tick, intervalMs);
    };
    tick();
  });
}

/**
 * Distance walked (m), the touch rate (Hz) and the slowest and fastest half second between
 * `steadyFromMs` and `steadyToMs` of the walk (m/s).
 */
export function walkSummary(samples, { durationMs, steadyFromMs, steadyToMs }) {
  const z = (ms) => {
    const i = samples.findIndex(([t]) => t >= ms);
    return i < 0 ? samples.at(-1)[1] : samples[i][1];
  };
  const during = samples.filter(([t]) => t <= durationMs);
  const rateHz = (during.length - 1) / (durationMs / 1000);
  const halves = [];
  for (let t = steadyFromMs; t + 500 <= steadyToMs; t += 500) halves.push((z(t + 500) - z(t)) / 0.5);
  return {
    distanceM: z(durationMs + TAIL_MS) - z(0), rateHz,
    slowestHalfSecond: Math.min(...halves), fastestHalfSecond: Math.max(...halves),
  };
}

/**
 * Opens the page at `url` in `browser` (harness.js), then walks for `durationMs` with touches every
 * `intervalMs`, drawing at most `drawFps` (0: full rate), the CPU throttled `throttle` times
 * (through the DevTools session `cdp`) and the page held `busyMs` after each touch (see
 * walkInPage); prints and returns the summary.
 */
export async function walkOnce({ browser, cdp, url }, label, { durationMs, steadyFromMs, steadyToMs, intervalMs, drawFps, throttle, busyMs = 0 }) {
  const { page } = browser;
  await page.goto(url);
  await waitFor(page, () => window.touchwalker?.state().connected, 'the session to open');
  await page.evaluate((fps) => window.touchwalker.limitDrawing(fps), drawFps);
  if (throttle) await cdp.send('Emulation.setCPUThrottlingRate', { rate: throttle });
  let samples;
  try {
    samples = await page.evaluate(walkInPage, [durationMs, intervalMs, TAIL_MS, busyMs]);
  } finally {
    if (throttle) await cdp.send('Emulation.setCPUThrottlingRate', { rate: 1 });
  }
  const s = walkSummary(samples, { durationMs, steadyFromMs, steadyToMs });
  console.log(`# ${label}: ${s.distanceM.toFixed(2)} m in ${durationMs / 1000} s, touches at ${s.rateHz.toFixed(1)} Hz, half-second speeds ${s.slowestHalfSecond.toFixed(2)}–${s.fastestHalfSecond.toFixed(2)} m/s`);
  return s;
}

/**
 * Judges `walks` (`[label, summary, leastHz]`) against `reference`: each within `tolerance` of its
 * distance and no half second slower than `stallShare` of its mean speed. A walk whose page ran its
 * touch timer under `leastHz`, or every walk when the reference itself stalled (a machine too busy
 * for the comparison), is reported through `t.diagnostic` and not judged; returns how many were
 * judged.
 */
export function judgeWalks(t, assert, reference, walks, { durationMs, tolerance = 0.1, stallShare = 0.35 }) {
  let judged = 0;
  const meanSpeed = reference.distanceM / (durationMs / 1000);
  if (reference.slowestHalfSecond <= stallShare * meanSpeed) {
    t.diagnostic(`the 60 Hz reference itself stalled (a half second at ${reference.slowestHalfSecond.toFixed(2)} m/s): the machine is too busy to judge the others against it`);
    return 0;
  }
  for (const [label, s, leastHz] of walks) {
    const ratio = s.distanceM / reference.distanceM;
    console.log(`# ${label}: ${(100 * ratio).toFixed(0)} % of the 60 Hz walk`);
    if (s.rateHz < leastHz) {
      t.diagnostic(`${label}: the page ran its touch timer at ${s.rateHz.toFixed(1)} Hz (under ${leastHz} Hz): the machine is too busy to judge this walk`);
      continue;
    }
    judged += 1;
    assert.ok(Math.abs(ratio - 1) <= tolerance, `${label}: ${(100 * ratio).toFixed(0)} % of the 60 Hz walk's distance`);
    assert.ok(s.slowestHalfSecond > stallShare * meanSpeed,
      `${label}: a half second at ${s.slowestHalfSecond.toFixed(2)} m/s in the middle of the walk (stop-and-go)`);
  }
  return judged;
}
