// Decodes Sparkplug B payloads with Eclipse Tahu's JavaScript library (sparkplug-payload on
// npm), a code base independent of the controller's Python encoder.
// stdin: one JSON object per line {"topic": ..., "b64": base64 payload}
// stdout: one JSON object per line {"topic", "seq", "timestamp", "metrics": [...]}
// (64-bit integers, Long objects in Tahu, are written as numbers).
'use strict';
const readline = require('readline');
const sparkplug = require('sparkplug-payload').get('spBv1.0');

function plain(value) {
  if (value !== null && typeof value === 'object' && typeof value.toNumber === 'function') {
    return value.toNumber();
  }
  if (Array.isArray(value)) return value.map(plain);
  if (value !== null && typeof value === 'object') {
    const out = {};
    for (const [k, v] of Object.entries(value)) out[k] = plain(v);
    return out;
  }
  return value;
}

const rl = readline.createInterface({ input: process.stdin });
rl.on('line', (line) => {
  if (!line.trim()) return;
  const msg = JSON.parse(line);
  const decoded = sparkplug.decodePayload(Buffer.from(msg.b64, 'base64'));
  process.stdout.write(JSON.stringify({ topic: msg.topic, ...plain(decoded) }) + '\n');
});
