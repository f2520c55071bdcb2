// Load a page in headless system Chromium (playwright-core, no bundled browser),
// wait, take a screenshot, and print a JSON report of console messages and page errors.
//
//   node screenshot.mjs URL OUT.png [WAIT_MS] [WIDTHxHEIGHT]
//
// Chromium runs with a fresh user-data-dir, no network but 127.0.0.1, and
// software WebGL (SwiftShader) for the Rerun web viewer (&renderer=webgl).
import { chromium } from 'playwright-core';
import fs from 'node:fs';
import os from 'node:os';
import path from 'node:path';

const [url, out, waitArg, sizeArg] = process.argv.slice(2);
if (!url || !out) {
  console.error('usage: node screenshot.mjs URL OUT.png [WAIT_MS] [WIDTHxHEIGHT]');
  process.exit(2);
}
const waitMs = Number(waitArg || 15000);
const [width, height] = (sizeArg || '1600x1000').split('x').map(Number);
const executablePath = process.env.CHROMIUM || '/usr/bin/chromium';
const userDataDir = fs.mkdtempSync(path.join(os.tmpdir(), 'swarm-chromium-'));
const report = { url, console: [], pageErrors: [], failedRequests: [], crashed: false };
const t0 = Date.now();
const since = () => Date.now() - t0;   // ms since launch, to tell when something happened

const context = await chromium.launchPersistentContext(userDataDir, {
  executablePath,
  headless: true,
  viewport: { width, height },
  args: [
    '--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
    '--disable-background-networking', '--disable-component-update', '--disable-sync',
    '--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1',
  ],
});
try {
  const page = context.pages()[0] || (await context.newPage());
  page.on('console', (m) => report.console.push({ t: since(), type: m.type(), text: m.text().slice(0, 500) }));
  page.on('pageerror', (e) => report.pageErrors.push(`${since()} ms: ${String(e.message || e).slice(0, 500)}`));
  page.on('crash', () => { report.crashed = true; });
  page.on('requestfailed', (r) => report.failedRequests.push({ t: since(), url: r.url(), error: (r.failure() || {}).errorText }));
  await page.goto(url, { waitUntil: 'load', timeout: 60000 });
  await page.waitForSelector('canvas', { timeout: 60000 });
  await page.waitForTimeout(waitMs);
  await page.screenshot({ path: out });
  report.title = await page.title();
} finally {
  await context.close();
  fs.rmSync(userDataDir, { recursive: true, force: true });
}
console.log(JSON.stringify(report));
