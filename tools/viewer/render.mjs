// Render glTF files with three.js in headless Chromium (WebGL through SwiftShader).
//
//   node tools/viewer/render.mjs JOBS.json
//
// JOBS.json: {"width": 512, "height": 512, "jobs": [{
//     "gltf": "/abs/x.glb", "out": "/abs/x.png",
//     "camera": {"position": [0, 0.5, 0], "target": [0, 0, 0], "up": [0, 0, -1], "fov_deg": 25},
//     "light": {"direction": [0, -1, 0], "intensity": 1.0, "color": [1, 1, 1]},
//     "ambient": 0.0, "specular": true, "background": [0, 0, 0]}, ...]}
// Coordinates are glTF's (metres, +Y up); light.direction is the direction the light travels.
// Writes each PNG (8-bit sRGB, no tone mapping) and prints JSON on stdout: {results: [one entry
// per job: {out, ms, materials: [what three.js built from the glTF], webgl, three}], console: [the
// page's warnings and errors]}.
//
// Files are served from 127.0.0.1 only (an ephemeral port): /viewer/ (this folder's page/),
// /three/ (node_modules/three) and /asset/<k>/ (the folder of job k's glTF).  The browser is the
// system Chromium of browser.mjs.
import fsp from 'node:fs/promises';
import http from 'node:http';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { launchChromium, watchPage } from './browser.mjs';

const here = path.dirname(fileURLToPath(import.meta.url));
const MIME = { '.html': 'text/html', '.js': 'text/javascript', '.mjs': 'text/javascript', '.json': 'application/json',
  '.gltf': 'model/gltf+json', '.glb': 'model/gltf-binary', '.bin': 'application/octet-stream', '.png': 'image/png',
  '.jpg': 'image/jpeg' };

function serve(roots) {
  // roots: {prefix: folder}; resolves only inside the folder
  const server = http.createServer(async (req, res) => {
    try {
      if (req.url === '/favicon.ico') { res.writeHead(204); res.end(); return; }
      const url = decodeURIComponent(new URL(req.url, 'http://x').pathname);
      const prefix = Object.keys(roots).find((p) => url.startsWith(p));
      if (!prefix) throw new Error('no route');
      const base = path.resolve(roots[prefix]);
      const file = path.resolve(base, '.' + url.slice(prefix.length - 1));
      if (file !== base && !file.startsWith(base + path.sep)) throw new Error('outside root');
      const data = await fsp.readFile(file);
      res.writeHead(200, { 'Content-Type': MIME[path.extname(file).toLowerCase()] ?? 'application/octet-stream' });
      res.end(data);
    } catch (e) {
      res.writeHead(404); res.end(String(e));
    }
  });
  return new Promise((resolve) => server.listen(0, '127.0.0.1', () => resolve(server)));
}

const spec = JSON.parse(await fsp.readFile(process.argv[2], 'utf8'));
const width = spec.width ?? 512, height = spec.height ?? 512;
const roots = { '/viewer/': path.join(here, 'page'), '/three/': path.join(here, 'node_modules', 'three') };
spec.jobs.forEach((j, k) => { roots[`/asset/${k}/`] = path.dirname(path.resolve(j.gltf)); });
const server = await serve(roots);
const port = server.address().port;
const results = [];
let close = async () => {};
try {
  const chromium = await launchChromium(width, height);
  close = chromium.close;
  const page = await chromium.browser.newPage();
  const log = watchPage(page);
  await page.setViewport({ width, height, deviceScaleFactor: 1 });
  await page.goto(`http://127.0.0.1:${port}/viewer/render.html`, { waitUntil: 'load' });
  await page.waitForFunction('window.viewerReady === true', { timeout: 60000 });
  for (const [k, j] of spec.jobs.entries()) {
    const job = { ...j, width, height, url: `/asset/${k}/${encodeURIComponent(path.basename(j.gltf))}` };
    const r = await page.evaluate((job) => window.renderJob(job), job);
    await fsp.writeFile(j.out, Buffer.from(r.png.split(',')[1], 'base64'));
    delete r.png;
    results.push({ out: j.out, ...r });
  }
  console.log(JSON.stringify({ results, console: log.console }, null, 1));
} finally {
  await close();
  server.close();
}
