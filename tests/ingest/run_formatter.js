// Runs badge.js the way a network server does: in a fresh V8 context with no require, module or
// process (so the formatter cannot depend on node), in strict mode, one call per request.
//
//   node run_formatter.js ingest/formatter/badge.js < requests.json > results.json
//
// requests.json: [{"fn": "decodeUplink" | "encodeDownlink" | "decodeDownlink", "input": {...}}, ...]
// results.json:  [{"result": <the function's return value>} | {"exception": "<message>"}, ...]
'use strict';
var fs = require('fs');
var vm = require('vm');

var source = fs.readFileSync(process.argv[2], 'utf8');
var context = vm.createContext({});
// Strict mode: ChirpStack v4 has evaluated formatters as ES modules, which are always strict.
vm.runInContext("'use strict'; " + source, context, { filename: process.argv[2] });

var requests = JSON.parse(fs.readFileSync(0, 'utf8'));
var results = requests.map(function (request) {
  try {
    // JSON round trip of the input: the formatter gets plain objects created in its own context
    context.__input = JSON.parse(JSON.stringify(request.input));
    var result = vm.runInContext(request.fn + '(__input)', context);
    return { result: JSON.parse(JSON.stringify(result)) };
  } catch (error) {
    return { exception: String(error && error.message ? error.message : error) };
  }
});
process.stdout.write(JSON.stringify(results));
