// Validate GLB files with the Khronos glTF validator (npm package gltf-validator).
//   node gltf_validate.js FILE.glb ...   prints one JSON report per file: {file, errors, warnings, messages, info}
const fs = require("fs");
const validator = require("gltf-validator");

(async () => {
  for (const file of process.argv.slice(2)) {
    const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(file)));
    const messages = report.issues.messages
      .filter((m) => m.severity <= 1)
      .map((m) => `${m.severity === 0 ? "error" : "warning"} ${m.code} ${m.pointer || ""}: ${m.message}`);
    console.log(JSON.stringify({ file, errors: report.issues.numErrors, warnings: report.issues.numWarnings,
                                 messages, info: report.info }));
  }
})().catch((error) => { console.error(`gltf-validator: ${error}`); process.exit(2); });
