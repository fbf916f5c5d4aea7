// Builds the browser assets the service serves from its package (service/api/static/bundle/): the viewer bundled
// with three.js by esbuild, Swagger UI and ReDoc for /docs and /redoc, their licences, and MANIFEST.json (package
// versions and sha256 of every file). `npm run build` writes them; `npm run check` rebuilds into a temporary folder
// and fails if the committed files differ (CI runs it after `npm ci`).
import { build } from "esbuild";
import { createHash } from "node:crypto";
import { cp, mkdir, mkdtemp, readdir, readFile, rm, writeFile } from "node:fs/promises";
import { tmpdir } from "node:os";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";

const here = dirname(fileURLToPath(import.meta.url));
const target = join(here, "..", "service", "api", "static", "bundle");
const modules = join(here, "node_modules");
const check = process.argv.includes("--check");

const copies = {
  "swagger-ui-bundle.js": "swagger-ui-dist/swagger-ui-bundle.js",
  "swagger-ui.css": "swagger-ui-dist/swagger-ui.css",
  "redoc.standalone.js": "redoc/bundles/redoc.standalone.js",
  "licenses/three.LICENSE": "three/LICENSE",
  "licenses/swagger-ui-dist.LICENSE": "swagger-ui-dist/LICENSE",
  "licenses/swagger-ui-dist.NOTICE": "swagger-ui-dist/NOTICE",
  "licenses/redoc.LICENSE": "redoc/LICENSE",
};

async function version(pkg) {
  return JSON.parse(await readFile(join(modules, pkg, "package.json"), "utf8")).version;
}

async function files(dir, prefix = "") {
  const out = [];
  for (const entry of await readdir(dir, { withFileTypes: true })) {
    const rel = prefix + entry.name;
    if (entry.isDirectory()) out.push(...(await files(join(dir, entry.name), rel + "/")));
    else out.push(rel);
  }
  return out.sort();
}

async function buildInto(out) {
  await rm(out, { recursive: true, force: true });
  await mkdir(join(out, "licenses"), { recursive: true });
  await build({
    entryPoints: [join(here, "src", "viewer", "main.js")], bundle: true, format: "esm", minify: true,
    target: "es2020", outfile: join(out, "viewer.js"), legalComments: "eof", logLevel: "warning",
  });
  for (const [name, source] of Object.entries(copies)) await cp(join(modules, source), join(out, name));
  const manifest = {
    generated_by: "web/build.mjs (cd web && npm ci && npm run build); do not edit these files by hand",
    packages: Object.fromEntries(await Promise.all(
      ["three", "swagger-ui-dist", "redoc", "esbuild"].map(async (p) => [p, await version(p)]))),
    files: {},
  };
  for (const name of await files(out)) {
    manifest.files[name] = createHash("sha256").update(await readFile(join(out, name))).digest("hex");
  }
  await writeFile(join(out, "MANIFEST.json"), JSON.stringify(manifest, null, 2) + "\n");
}

if (check) {
  const tmp = await mkdtemp(join(tmpdir(), "grasp-web-"));
  await buildInto(tmp);
  const want = await readFile(join(tmp, "MANIFEST.json"), "utf8");
  let have = "";
  try { have = await readFile(join(target, "MANIFEST.json"), "utf8"); } catch { /* missing */ }
  const committed = have ? JSON.parse(have).files : {};
  const differ = Object.entries(JSON.parse(want).files).filter(([n, h]) => committed[n] !== h).map(([n]) => n);
  for (const name of Object.keys(committed)) {
    const now = await readFile(join(target, name)).catch(() => null);
    if (!now || createHash("sha256").update(now).digest("hex") !== committed[name]) differ.push(name);
  }
  await rm(tmp, { recursive: true, force: true });
  if (want !== have || differ.length) {
    console.error(`service/api/static/bundle is not what web/build.mjs makes (${[...new Set(differ)].join(", ") ||
                  "MANIFEST.json"}): run 'cd web && npm ci && npm run build' and commit the result`);
    process.exit(1);
  }
  console.log("service/api/static/bundle matches web/build.mjs");
} else {
  await buildInto(target);
  console.log(`wrote ${target}`);
}
