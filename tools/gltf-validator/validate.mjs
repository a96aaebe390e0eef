// Validate one glTF 2.0 asset (.glb or .gltf) with the Khronos glTF-Validator.
//
//   node tools/gltf-validator/validate.mjs FILE [--max-issues N]
//
// Prints the validator's report as one JSON object on stdout and exits
//   0 when the report has no errors (warnings, infos and hints are allowed),
//   1 when it has errors,
//   2 on a usage error, an unreadable file, or when the validator could not parse the input at all.
// Install the validator first with `npm ci` in this folder (tools/gltf_check.py does that itself).
import { readFile } from "node:fs/promises";
import path from "node:path";
import validator from "gltf-validator";

const args = process.argv.slice(2);
let maxIssues = 0; // 0 = unlimited
const files = [];
for (let i = 0; i < args.length; i++) {
  if (args[i] === "--max-issues") {
    maxIssues = Number(args[++i]);
    if (!Number.isInteger(maxIssues) || maxIssues < 0) {
      console.error("--max-issues needs a non-negative integer");
      process.exit(2);
    }
  } else {
    files.push(args[i]);
  }
}
if (files.length !== 1) {
  console.error("usage: node validate.mjs FILE [--max-issues N]");
  process.exit(2);
}
const file = files[0];

let data;
try {
  data = await readFile(file);
} catch (err) {
  console.error(`cannot read ${file}: ${err.message}`);
  process.exit(2);
}

let report;
try {
  report = await validator.validateBytes(new Uint8Array(data), {
    uri: path.basename(file),
    maxIssues,
    writeTimestamp: false,
    // A .gltf may reference external buffers and images next to it.
    externalResourceFunction: (uri) =>
      readFile(path.resolve(path.dirname(file), decodeURIComponent(uri))).then((b) => new Uint8Array(b)),
  });
} catch (err) {
  console.error(`glTF-Validator could not validate ${file}: ${err}`);
  process.exit(2);
}
console.log(JSON.stringify(report));
process.exit(report.issues.numErrors > 0 ? 1 : 0);
