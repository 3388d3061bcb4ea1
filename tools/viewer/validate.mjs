// Run the Khronos glTF-Validator (npm `gltf-validator`) on .gltf / .glb files.
//
//   node tools/viewer/validate.mjs FILE [FILE ...]
//
// Prints one JSON array on stdout, one entry per file:
//   {file, validatorVersion, numErrors, numWarnings, numInfos, numHints, messages: [...]}
// External resources (.bin, images) are read relative to each file, so images are
// validated too.  Exit status: 0 when every file has 0 errors and 0 warnings, 1 when
// some file has any, 2 when a file cannot be read or parsed as glTF at all.
import fs from 'node:fs/promises';
import path from 'node:path';
import * as validator from 'gltf-validator';

async function validateFile(file) {
  const bytes = new Uint8Array(await fs.readFile(file));
  const report = await validator.validateBytes(bytes, {
    uri: path.basename(file),
    maxIssues: 0,            // report everything
    writeTimestamp: false,
    externalResourceFunction: async (uri) =>
      new Uint8Array(await fs.readFile(path.resolve(path.dirname(file), decodeURIComponent(uri)))),
  });
  const issues = report.issues;
  return {
    file,
    validatorVersion: report.validatorVersion,
    numErrors: issues.numErrors,
    numWarnings: issues.numWarnings,
    numInfos: issues.numInfos,
    numHints: issues.numHints,
    messages: issues.messages,
    info: report.info ?? null,
  };
}

const files = process.argv.slice(2);
if (files.length === 0) {
  console.error('usage: node validate.mjs FILE.gltf|FILE.glb ...');
  process.exit(2);
}
const results = [];
let status = 0;
for (const f of files) {
  try {
    const r = await validateFile(f);
    if (r.numErrors > 0 || r.numWarnings > 0) status = Math.max(status, 1);
    results.push(r);
  } catch (e) {
    status = 2;
    results.push({ file: f, fatal: String(e && e.message ? e.message : e) });
  }
}
console.log(JSON.stringify(results, null, 1));
process.exit(status);
