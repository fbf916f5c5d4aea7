// The Khronos glTF validator on glTF/GLB files: `node web/validate.mjs FILE...` prints one JSON line per file
// ({file, errors, warnings, infos, hints, messages}) and exits 1 if any file has an error.
import { readFile } from "node:fs/promises";
import validator from "gltf-validator";

let failed = false;
for (const file of process.argv.slice(2)) {
  const data = new Uint8Array(await readFile(file));
  const report = await validator.validateBytes(data, { maxIssues: 200 });
  const issues = report.issues;
  const messages = issues.messages.map(({ code, message, severity, pointer }) => ({ code, message, severity, pointer }));
  console.log(JSON.stringify({ file, errors: issues.numErrors, warnings: issues.numWarnings, infos: issues.numInfos,
                               hints: issues.numHints, messages }));
  failed ||= issues.numErrors > 0;
}
process.exit(failed ? 1 : 0);
