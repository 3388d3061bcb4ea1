// Open one page in headless Chromium (browser.mjs) and run steps on it, as a person would.
//
//   node tools/viewer/page_check.mjs SPEC.json
//
// SPEC.json: {"url": "file:///abs/report.html" or "http://127.0.0.1:PORT/report.html",
//   "width": 1200, "height": 900, "steps": [STEP, ...]}, each STEP one of
//   {"do": "wait", "js": "EXPR", "timeout_ms": 120000}   until EXPR is truthy; returns its value
//   {"do": "eval", "js": "EXPR"}                          returns EXPR's value (awaited)
//   {"do": "click", "selector": "CSS"}
//   {"do": "drag", "selector": "CSS", "from": [fx, fy], "to": [fx, fy], "moves": 10}
//        left-button drag between two points given as fractions of the element's box
//   {"do": "screenshot", "out": "/abs/x.png", "selector": "CSS"}   the element (else the viewport;
//        "full_page": true for the whole page); returns {out, width, height}
//   {"do": "images"}   every <img>: {src (attribute), url (what the browser loaded), complete,
//        width, height (natural size), sha256 (of the bytes fetch(url) gets; null on file://)}
// Prints JSON: {steps: [each step's result], console: [warnings, errors, uncaught exceptions],
// requests: [every URL the page asked for], failed: [requests that failed, with the reason]}.
import fsp from 'node:fs/promises';
import { launchChromium, watchPage } from './browser.mjs';

const IMAGES = async () => {
  const out = [];
  for (const img of document.images) {
    let sha256 = null;
    if (location.protocol.startsWith('http')) {
      const bytes = await (await fetch(img.currentSrc)).arrayBuffer();
      sha256 = [...new Uint8Array(await crypto.subtle.digest('SHA-256', bytes))]
        .map((b) => b.toString(16).padStart(2, '0')).join('');
    }
    out.push({ src: img.getAttribute('src'), url: img.currentSrc, complete: img.complete,
      width: img.naturalWidth, height: img.naturalHeight, sha256 });
  }
  return out;
};

async function box(page, selector) {
  const el = await page.$(selector);
  if (!el) throw new Error(`no element ${selector}`);
  await el.scrollIntoView();
  return { el, b: await el.boundingBox() };
}

async function run(page, step) {
  switch (step.do) {
    case 'wait':
      return (await page.waitForFunction(step.js, { timeout: step.timeout_ms ?? 120000, polling: 100 })).jsonValue();
    case 'eval':
      return page.evaluate(step.js);
    case 'click':
      await (await box(page, step.selector)).el.click();
      return null;
    case 'drag': {
      const { b } = await box(page, step.selector);
      const at = ([fx, fy]) => [b.x + fx * b.width, b.y + fy * b.height];
      const [x0, y0] = at(step.from), [x1, y1] = at(step.to);
      await page.mouse.move(x0, y0);
      await page.mouse.down({ button: 'left' });
      await page.mouse.move(x1, y1, { steps: step.moves ?? 10 });
      await page.mouse.up({ button: 'left' });
      return { from: [x0, y0], to: [x1, y1] };
    }
    case 'screenshot': {
      const target = step.selector ? (await box(page, step.selector)).el : page;
      const png = await target.screenshot({ type: 'png', fullPage: step.full_page ?? false });
      await fsp.writeFile(step.out, png);
      return { out: step.out, width: png.readUInt32BE(16), height: png.readUInt32BE(20) };
    }
    case 'images':
      return page.evaluate(IMAGES);
    default:
      throw new Error(`unknown step ${JSON.stringify(step)}`);
  }
}

const spec = JSON.parse(await fsp.readFile(process.argv[2], 'utf8'));
const width = spec.width ?? 1200, height = spec.height ?? 900;
const { browser, close } = await launchChromium(width, height);
try {
  const page = await browser.newPage();
  const log = watchPage(page);
  await page.setViewport({ width, height, deviceScaleFactor: 1 });
  await page.goto(spec.url, { waitUntil: 'load', timeout: 120000 });
  const steps = [];
  for (const step of spec.steps ?? []) steps.push(await run(page, step));
  console.log(JSON.stringify({ steps, ...log }, null, 1));
} finally {
  await close();
}
