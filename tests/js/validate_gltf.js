// Print the Khronos glTF validator's issues for each .glb named on the command line, as JSON.
const path = require("path");
const fs = require("fs");
const validator = require(path.resolve(process.argv[2], "gltf-validator"));
Promise.all(process.argv.slice(3).map((file) =>
  validator.validateBytes(new Uint8Array(fs.readFileSync(file))).then((report) => report.issues)))
  .then((issues) => console.log(JSON.stringify(issues)))
  .catch((error) => { console.error(String(error)); process.exit(1); });
