// A TCP proxy between the browser and `lidarmill serve` that can cut every connection at
// once, for real: the sockets are destroyed on both sides, and for `outageMs` afterwards new
// connections are dropped as soon as they come, as a network that went away would.

import net from "node:net";

export class CuttingProxy {
  constructor(targetPort) {
    this.targetPort = targetPort;
    this.sockets = new Set();
    this.upBytes = 0; // browser -> service, since the start
    this.cuts = [];   // byte counts at which to cut, ascending
    this.cutsDone = [];
    this.outageUntil = 0;
    this.outageMs = 0;
    this.server = net.createServer((client) => this.accept(client));
  }

  listen() {
    return new Promise((resolve) => this.server.listen(0, "127.0.0.1", () => resolve(this.server.address().port)));
  }

  /** Cuts every connection when `bytes` more have gone up, for each value of `at`. */
  cutAfter(at, outageMs = 1500) {
    this.cuts = at.map((b) => this.upBytes + b).sort((a, b) => a - b);
    this.outageMs = outageMs;
  }

  cutAll(reason) {
    this.cutsDone.push({ at: this.upBytes, reason, time: Date.now() });
    this.outageUntil = Date.now() + this.outageMs;
    for (const s of this.sockets) s.destroy();
    this.sockets.clear();
  }

  accept(client) {
    if (Date.now() < this.outageUntil) { client.destroy(); return; }
    const upstream = net.connect(this.targetPort, "127.0.0.1");
    this.sockets.add(client);
    this.sockets.add(upstream);
    const forget = () => { this.sockets.delete(client); this.sockets.delete(upstream); client.destroy(); upstream.destroy(); };
    client.on("error", forget); upstream.on("error", forget);
    client.on("close", forget); upstream.on("close", forget);
    client.on("data", (chunk) => {
      this.upBytes += chunk.length;
      if (!upstream.write(chunk)) { client.pause(); upstream.once("drain", () => client.resume()); }
      if (this.cuts.length && this.upBytes >= this.cuts[0]) {
        this.cuts.shift();
        this.cutAll("after " + this.upBytes + " bytes up");
      }
    });
    upstream.on("data", (chunk) => {
      if (!client.write(chunk)) { upstream.pause(); client.once("drain", () => upstream.resume()); }
    });
  }

  close() {
    for (const s of this.sockets) s.destroy();
    return new Promise((r) => this.server.close(r));
  }
}
