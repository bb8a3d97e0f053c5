// Loads the page of `nvs view` in Debian's Chromium (headless, software WebGL) and screenshots its view.
//
//   node shot.mjs URL OUT.png [--camera K] [--frames N] [--newer OUT2.png] [--page PAGE.png] [--timeout SECONDS]
//
// Waits until the page shows a model (and, with --camera, camera K) and has drawn N frames since (60
// by default: Spark sorts the splats in a worker over the first frames), then writes the canvas to
// OUT.png. With --newer it then waits for a model of a later training step, drawn as many frames, and
// writes that view to OUT2.png. --page also writes the whole page (the README's picture). Prints the
// page's state (window.nvsView) at each shot as JSON.
import { chromium } from 'playwright-core';

const [url, out, ...rest] = process.argv.slice(2);
const option = (name) => {
  const i = rest.indexOf(name);
  return i >= 0 ? rest[i + 1] : undefined;
};
const camera = option('--camera');
const newer = option('--newer');
const frames = Number(option('--frames') ?? 60);
const timeout = 1000 * Number(option('--timeout') ?? 240);

const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? '/usr/bin/chromium',
  args: ['--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist', '--no-sandbox'],
});
try {
  const page = await browser.newPage({ viewport: { width: 1280, height: 900 }, deviceScaleFactor: 1 });
  const logs = [];
  page.on('console', (m) => logs.push(`${m.type()}: ${m.text()}`));
  page.on('pageerror', (e) => logs.push(`pageerror: ${e.message}`));
  await page.goto(url);
  const drawn = async (condition) => {
    try {
      await page.waitForFunction(condition, null, { timeout, polling: 250 });
    } catch (e) {
      const state = await page.evaluate(() => JSON.stringify(window.nvsView ?? null));
      throw new Error(`the page did not draw: ${e.message}\nstate ${state}\n${logs.join('\n')}`);
    }
  };
  const cameraIndex = camera === undefined ? null : Number(camera);
  await drawn(
    `window.nvsView && window.nvsView.version && window.nvsView.frames >= ${frames} &&
     ${cameraIndex === null ? 'true' : `window.nvsView.camera === ${cameraIndex}`}`,
  );
  await page.locator('#view').screenshot({ path: out });
  if (option('--page')) await page.screenshot({ path: option('--page') });
  const first = await page.evaluate(() => ({ ...window.nvsView }));
  console.log(JSON.stringify(first));
  if (newer) {
    await drawn(`window.nvsView.step !== null && window.nvsView.step > ${first.step ?? -1} &&
                 window.nvsView.frames >= ${frames}`);
    await page.locator('#view').screenshot({ path: newer });
    console.log(JSON.stringify(await page.evaluate(() => ({ ...window.nvsView }))));
  }
  if (first.error) throw new Error(`page error: ${first.error}`);
} finally {
  await browser.close();
}
