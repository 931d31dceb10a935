// Progressive download of an animation's frames from GET /v1/animations/{id}/points (FITEPTS1,
// int16): one small request first, so that the first frame shows quickly, then larger chunks in
// order. Frames can be shown as soon as their chunk has arrived.

import { decodeFrame, parsePointbin } from "./pointbin.js";

export const FIRST_CHUNK = 1;
export const CHUNK = 16;

export class FrameStore {
  /**
   * @param {import("./api.js").Api} api
   * @param {{id: string, frames: number, points: number}} animation a finished animation
   */
  constructor(api, animation, { firstChunk = FIRST_CHUNK, chunk = CHUNK } = {}) {
    this.api = api;
    this.animation = animation;
    this.total = animation.frames;
    this.points = animation.points;
    this.firstChunk = firstChunk;
    this.chunk = chunk;
    this.chunks = []; // parsed files, in frame order
    this.owner = new Array(this.total); // frame -> [chunk index, frame within it]
    this.loaded = 0; // frames 0..loaded-1 have arrived
    this.bytes = 0;
    this.controller = new AbortController();
  }

  /** Downloads every frame in order; `onProgress(store)` after each chunk. Rejects on errors. */
  async load(onProgress) {
    while (this.loaded < this.total) {
      const count = this.loaded === 0 ? this.firstChunk : this.chunk;
      const path = `/v1/animations/${encodeURIComponent(this.animation.id)}/points?start=${this.loaded}&count=${count}&encoding=int16`;
      const buffer = await this.api.binary(path, { signal: this.controller.signal });
      const parsed = parsePointbin(buffer);
      if (parsed.header.first_frame !== this.loaded || parsed.points !== this.points) {
        throw new Error(`unexpected chunk: frames from ${parsed.header.first_frame}, ${parsed.points} points`);
      }
      const index = this.chunks.push(parsed) - 1;
      for (let t = 0; t < parsed.frames; t++) this.owner[this.loaded + t] = [index, t];
      this.loaded += parsed.frames;
      this.bytes += buffer.byteLength;
      onProgress?.(this);
    }
  }

  abort() {
    this.controller.abort();
  }

  has(frame) {
    return frame < this.loaded;
  }

  /** Writes frame `frame` (0-based, already loaded) into the two N x 3 arrays. */
  read(frame, positions, normals) {
    const [index, t] = this.owner[frame];
    decodeFrame(this.chunks[index], t, positions, normals);
  }

  /** The bounding box [min, max] of every frame loaded so far (from the int16 files' headers). */
  bounds() {
    const lo = [Infinity, Infinity, Infinity];
    const hi = [-Infinity, -Infinity, -Infinity];
    for (const c of this.chunks) {
      for (let a = 0; a < 3; a++) {
        lo[a] = Math.min(lo[a], c.bboxMin[a]);
        hi[a] = Math.max(hi[a], c.bboxMax[a]);
      }
    }
    return [lo, hi];
  }
}
