// Bundles the viewer (src/main.js with three.js and src/viewer.css) into dist/ with esbuild.
// Run by `make viewer` (after `npm ci`); dist/ is not committed.
import { build } from "esbuild";
import { readFileSync, rmSync, writeFileSync } from "node:fs";
import { gzipSync } from "node:zlib";
import { fileURLToPath } from "node:url";

const here = fileURLToPath(new URL(".", import.meta.url));
rmSync(`${here}dist`, { recursive: true, force: true });
const result = await build({
  absWorkingDir: here,
  entryPoints: { viewer: "src/main.js" },
  bundle: true,
  format: "esm",
  target: "es2022",
  minify: true,
  legalComments: "eof",
  outdir: "dist",
  metafile: true,
  logLevel: "warning",
});
// Each file also precompressed (the API sends the .gz to clients that accept gzip).
for (const [name, out] of Object.entries(result.metafile.outputs)) {
  const gz = gzipSync(readFileSync(`${here}${name}`), { level: 9 });
  writeFileSync(`${here}${name}.gz`, gz);
  console.log(`${name}: ${(out.bytes / 1024).toFixed(1)} KiB (${(gz.length / 1024).toFixed(1)} KiB gzipped)`);
}
