// The system Chromium for tools/viewer's scripts: headless, WebGL through SwiftShader, a fresh
// profile in a temp folder, nothing that reaches the network by itself.
//
//   const { browser, close } = await launchChromium(width, height);
//
// The browser is $CHROMIUM, else /usr/bin/chromium (Debian's package `chromium`).
import fs from 'node:fs';
import fsp from 'node:fs/promises';
import os from 'node:os';
import path from 'node:path';
import puppeteer from 'puppeteer-core';

export const CHROMIUM_ARGS = ['--no-sandbox', '--disable-gpu', '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
  '--disable-quic', '--no-first-run', '--disable-background-networking', '--disable-component-update',
  '--disable-sync', '--disable-extensions', '--disable-default-apps', '--mute-audio'];

export async function launchChromium(width, height) {
  const profile = await fsp.mkdtemp(path.join(os.tmpdir(), 'svbrdf-viewer-'));
  let browser;
  try {
    browser = await puppeteer.launch({
      executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
      headless: true,
      userDataDir: profile,
      args: [...CHROMIUM_ARGS, `--window-size=${width},${height}`],
    });
  } catch (e) {
    fs.rmSync(profile, { recursive: true, force: true });
    throw e;
  }
  const close = async () => {
    try { await browser.close(); } finally { fs.rmSync(profile, { recursive: true, force: true }); }
  };
  return { browser, close };
}

// Collect what a page says: console warnings and errors, uncaught exceptions, every request and
// the failed ones.
export function watchPage(page) {
  const log = { console: [], requests: [], failed: [] };
  page.on('console', (m) => { if (!['log', 'debug', 'info'].includes(m.type())) log.console.push(`${m.type()}: ${m.text()}`); });
  page.on('pageerror', (e) => log.console.push(`pageerror: ${e.message}`));
  page.on('request', (r) => log.requests.push(r.url().slice(0, 200)));
  page.on('requestfailed', (r) => log.failed.push(`${r.url().slice(0, 200)}: ${r.failure()?.errorText}`));
  return log;
}
