// Runs the Khronos glTF-Validator (npm `gltf-validator`) on each file named and prints one
// JSON line per file: {"file", "errors", "warnings", "infos", "hints", "messages": [...]}
// (messages: every error and warning, and the first infos). Exit code 0 once every file was
// read, whatever it reports: the caller judges the counts. Used by tests/it/gltf.rs.
//   node tools/gltf/validate.mjs OUT.glb [MORE.gltf ...]
import { readFile } from 'node:fs/promises';
import validator from 'gltf-validator';

for (const file of process.argv.slice(2)) {
  const bytes = new Uint8Array(await readFile(file));
  const report = await validator.validateBytes(bytes, {
    uri: file,
    maxIssues: 0,
    // koma writes one self-contained file: anything external is an error to report.
    externalResourceFunction: (uri) => Promise.reject(new Error(`external resource ${uri}`)),
  });
  const issues = report.issues;
  const messages = issues.messages
    .filter((m, i) => m.severity <= 1 || i < 20)
    .map((m) => ({ code: m.code, severity: m.severity, pointer: m.pointer, message: m.message }));
  console.log(JSON.stringify({
    file,
    validator: report.validatorVersion,
    errors: issues.numErrors,
    warnings: issues.numWarnings,
    infos: issues.numInfos,
    hints: issues.numHints,
    animations: report.info ? report.info.animationCount : null,
    messages,
  }));
}
