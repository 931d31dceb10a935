// Reader of the compact binary point format FITEPTS1 (application/vnd.fite.points), as specified in
// api/core/pointbin.py: "FITEPTS1", a uint32 header length H, a JSON header (padded so that 12 + H is a
// multiple of 4), then for each frame N x 3 positions followed by N x 3 normals, float32 or int16.

const MAGIC = "FITEPTS1";
const Q = 32767;
const STEPS = 2 * Q;

export class PointbinError extends Error {}

/**
 * Parses one file. The payload is viewed, not copied.
 * @param {ArrayBuffer} buffer
 * @returns {{header: object, frames: number, points: number, encoding: string,
 *            payload: Float32Array|Int16Array, bboxMin: number[]|null, bboxMax: number[]|null}}
 */
export function parsePointbin(buffer) {
  if (buffer.byteLength < 12) throw new PointbinError(`${buffer.byteLength} bytes, shorter than the 12-byte prefix`);
  const magic = new TextDecoder("ascii").decode(new Uint8Array(buffer, 0, 8));
  if (magic !== MAGIC) throw new PointbinError(`magic ${JSON.stringify(magic)}, not ${MAGIC}`);
  const headerLength = new DataView(buffer).getUint32(8, true);
  const start = 12 + headerLength;
  if (start > buffer.byteLength || start % 4) throw new PointbinError(`bad header length ${headerLength}`);
  const header = JSON.parse(new TextDecoder("utf-8").decode(new Uint8Array(buffer, 12, headerLength)));
  const { frames, points, encoding } = header;
  if (header.version !== 1) throw new PointbinError(`version ${header.version}, not 1`);
  if (!(Number.isInteger(frames) && frames >= 1 && Number.isInteger(points) && points >= 1)) {
    throw new PointbinError(`bad frames/points ${frames}/${points}`);
  }
  const values = frames * points * 6;
  const item = encoding === "float32" ? 4 : encoding === "int16" ? 2 : 0;
  if (!item) throw new PointbinError(`encoding ${JSON.stringify(encoding)}`);
  if (buffer.byteLength - start !== values * item) {
    throw new PointbinError(`payload of ${buffer.byteLength - start} bytes, ${values * item} expected`);
  }
  const payload = item === 4 ? new Float32Array(buffer, start, values) : new Int16Array(buffer, start, values);
  const int16 = encoding === "int16";
  return {
    header,
    frames,
    points,
    encoding,
    payload,
    bboxMin: int16 ? header.bbox_min : null,
    bboxMax: int16 ? header.bbox_max : null,
  };
}

/**
 * Writes frame `t` of a parsed file (0-based within the file) into `positions` and `normals`
 * (Float32Array of N x 3 each), dequantising int16 as the format says.
 */
export function decodeFrame(parsed, t, positions, normals) {
  const n3 = parsed.points * 3;
  const base = t * n3 * 2;
  const src = parsed.payload;
  if (parsed.encoding === "float32") {
    positions.set(src.subarray(base, base + n3));
    normals.set(src.subarray(base + n3, base + 2 * n3));
    return;
  }
  const lo = parsed.bboxMin;
  const scale = parsed.bboxMax.map((hi, a) => (hi - lo[a]) / STEPS);
  for (let i = 0; i < n3; i += 3) {
    for (let a = 0; a < 3; a++) {
      const e = scale[a];
      positions[i + a] = e > 0 ? lo[a] + (src[base + i + a] + Q) * e : lo[a];
      normals[i + a] = src[base + n3 + i + a] / Q;
    }
  }
}
