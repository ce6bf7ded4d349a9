// The Khronos glTF validator on one file: prints {errors, warnings, infos, messages} as JSON.
// Run by tests/test_gltf.py with NODE_PATH pointing at scripts/install.sh's .tools/node_modules.
const fs = require("fs");
const validator = require("gltf-validator");
validator
  .validateBytes(new Uint8Array(fs.readFileSync(process.argv[2])), { maxIssues: 100 })
  .then((r) => {
    const m = r.issues.messages.map((x) => `${x.code} ${x.pointer || ""}: ${x.message}`);
    console.log(JSON.stringify({ errors: r.issues.numErrors, warnings: r.issues.numWarnings, infos: r.issues.numInfos, messages: m }));
  })
  .catch((e) => {
    console.error(String(e));
    process.exit(1);
  });
