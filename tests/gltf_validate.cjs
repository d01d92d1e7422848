// Validate a glTF binary with the Khronos validator; prints {errors, warnings, messages} as JSON.
// GLTF_VALIDATOR names the installed package directory.
const validator = require(process.env.GLTF_VALIDATOR || 'gltf-validator');
const fs = require('fs');
const data = new Uint8Array(fs.readFileSync(process.argv[2]));
validator.validateBytes(data).then((r) => {
  console.log(JSON.stringify({errors: r.issues.numErrors, warnings: r.issues.numWarnings,
    messages: r.issues.messages.filter((m) => m.severity <= 1).slice(0, 10)}));
}, (e) => { console.error(String(e)); process.exit(2); });
