// Vendor three.js into the package: svbrdf_tool/outputs/viewer/three.bundle.js + three.LICENSE.
//
//   node tools/viewer/build_three_bundle.mjs           # (re)write both files
//   node tools/viewer/build_three_bundle.mjs --check   # exit 1 if the committed files differ
//
// three.js and esbuild are the versions package-lock.json pins (npm ci --prefix tools/viewer).
// The bundle is one minified classic script (IIFE, no import/export), so report.html can load it
// with <script src> from file:// as well as over http (docs/report.md, "The 3D view").
import fs from 'node:fs';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import * as esbuild from 'esbuild';

const here = path.dirname(fileURLToPath(import.meta.url));
const dest = path.resolve(here, '..', '..', 'svbrdf_tool', 'outputs', 'viewer');
const threeDir = path.join(here, 'node_modules', 'three');
const three = JSON.parse(fs.readFileSync(path.join(threeDir, 'package.json'), 'utf8'));
const banner = `/* three.js ${three.version} (npm three@${three.version}): THREE, GLTFLoader, OrbitControls, ` +
  `RoomEnvironment as the global SVBRDF_THREE. MIT licence: three.LICENSE beside this file. ` +
  `Built by tools/viewer/build_three_bundle.mjs with esbuild ${esbuild.version}. */`;
const result = await esbuild.build({
  absWorkingDir: here,
  entryPoints: ['bundle/three_entry.js'],
  bundle: true,
  format: 'iife',
  globalName: 'SVBRDF_THREE',
  minify: true,
  legalComments: 'eof',
  charset: 'utf8',
  banner: { js: banner },
  write: false,
  logLevel: 'warning',
});
const files = {
  'three.bundle.js': Buffer.from(result.outputFiles[0].contents),
  'three.LICENSE': fs.readFileSync(path.join(threeDir, 'LICENSE')),
};
if (process.argv.includes('--check')) {
  const stale = Object.entries(files).filter(([name, data]) => {
    const file = path.join(dest, name);
    return !fs.existsSync(file) || !fs.readFileSync(file).equals(data);
  }).map(([name]) => name);
  if (stale.length) {
    console.error(`not what build_three_bundle.mjs builds from the pinned packages: ${stale.join(', ')}`);
    process.exit(1);
  }
  console.log(`up to date: three ${three.version}, esbuild ${esbuild.version}`);
} else {
  fs.mkdirSync(dest, { recursive: true });
  for (const [name, data] of Object.entries(files)) fs.writeFileSync(path.join(dest, name), data);
  console.log(`wrote ${Object.keys(files).join(', ')} in ${dest} (${files['three.bundle.js'].length} bytes)`);
}
