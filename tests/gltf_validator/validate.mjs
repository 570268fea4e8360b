// Validate a .glb (or .gltf) with the Khronos glTF validator and print its JSON report.
//
//   node validate.mjs FILE.glb
//
// Exit status: 0 when the report has no errors, 1 when it has errors, 2 on bad usage
// or an unreadable/undetectable file.  The report goes to stdout either way so a
// caller (tests/test_scene_gltf.py) can show the issues.
import { readFile } from "node:fs/promises";
import path from "node:path";
import * as validator from "gltf-validator";

const file = process.argv[2];
if (!file) {
  console.error("usage: node validate.mjs FILE.glb");
  process.exit(2);
}

let data;
try {
  data = new Uint8Array(await readFile(file));
} catch (err) {
  console.error(`cannot read ${file}: ${err.message}`);
  process.exit(2);
}

try {
  const report = await validator.validateBytes(data, {
    uri: path.basename(file),
    maxIssues: 0, // report every issue
    writeTimestamp: false,
    externalResourceFunction: (uri) =>
      readFile(path.resolve(path.dirname(file), decodeURIComponent(uri))).then(
        (buf) => new Uint8Array(buf),
      ),
  });
  console.log(JSON.stringify(report, null, 2));
  process.exit(report.issues.numErrors > 0 ? 1 : 0);
} catch (err) {
  console.error(`validator could not process ${file}: ${err}`);
  process.exit(2);
}
