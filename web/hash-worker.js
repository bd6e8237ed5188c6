// Hashes a File in slices off the page's thread: posts {progress} as it goes, then {sha256}.
import { Sha256 } from "./sha256.js";

const SLICE_BYTES = 8 << 20;

self.onmessage = async (event) => {
  const file = event.data.file;
  try {
    const sha = new Sha256();
    let last = 0;
    for (let at = 0; at < file.size; at += SLICE_BYTES) {
      const bytes = new Uint8Array(await file.slice(at, at + SLICE_BYTES).arrayBuffer());
      sha.update(bytes);
      const now = Date.now();
      if (now - last > 200) {
        last = now;
        self.postMessage({ progress: Math.min(at + bytes.length, file.size) / file.size });
      }
    }
    self.postMessage({ sha256: sha.hex() });
  } catch (e) {
    self.postMessage({ error: String(e && e.message || e) });
  }
};
