// Writes a raw pulse file (.lmr, README "Formats": magic, u32 header length, JSON header,
// 32-byte pulse records) of about BYTES bytes, for the large upload test:
//   node make-lmr.mjs OUT BYTES
// The pulses are plausible and valid (times increasing at 100 kHz, a range and a scan angle
// sweeping +-30 deg, one return each), so that the service's validator accepts the file.

import fs from "node:fs";

const [out, bytesArg] = process.argv.slice(2);
const want = Number(bytesArg);
const header = Buffer.from(JSON.stringify({
  format: "lidarmill-raw", version: 1, time_system: "gps_sow", gps_week: 2400, strip: "big",
}));
const RECORD = 32, PER_BUFFER = 1 << 18;
const head = Buffer.alloc(12);
head.write("LMRAW01\n", 0, "latin1");
head.writeUInt32LE(header.length, 8);
const pulses = Math.max(1, Math.floor((want - 12 - header.length) / RECORD));
const fd = fs.openSync(out, "w");
fs.writeSync(fd, head);
fs.writeSync(fd, header);
const buf = Buffer.alloc(PER_BUFFER * RECORD);
const t0_s = 300000, dt_s = 1e-5, sweep_rad = (30 * Math.PI) / 180;
for (let done = 0; done < pulses; ) {
  const n = Math.min(PER_BUFFER, pulses - done);
  for (let i = 0; i < n; i++) {
    const k = done + i, o = i * RECORD;
    const phase = (k % 1000) / 1000;
    buf.writeDoubleLE(t0_s + k * dt_s, o);
    buf.writeDoubleLE(1000 + 50 * phase, o + 8);
    buf.writeFloatLE(sweep_rad * (2 * phase - 1), o + 16);
    buf.writeFloatLE(0, o + 20);
    buf.writeUInt16LE(100 + (k % 200), o + 24);
    buf.writeUInt8(1, o + 26);
    buf.writeUInt8(1, o + 27);
    buf.writeUInt32LE(0, o + 28);
  }
  fs.writeSync(fd, buf, 0, n * RECORD);
  done += n;
}
fs.closeSync(fd);
