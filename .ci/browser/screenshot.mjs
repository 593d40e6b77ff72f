// Screenshot a page (the Rerun web viewer) in Debian's chromium, driven by playwright-core.
//
//   node screenshot.mjs URL OUT.png [--width W] [--height H] [--min-s S] [--timeout-s T]
//
// The viewer paints into a WebGL canvas with the software rasteriser (swiftshader), which takes tens
// of seconds; "rendered" is judged from the pixels: a screenshot is taken every few seconds after
// --min-s, and the page counts as settled when two consecutive screenshots are identical.  The last
// screenshot is written to OUT.png either way; the exit code is 0 when the page settled, 3 when
// --timeout-s passed first, 1 on a browser error.
import { chromium } from "playwright-core";
import { writeFileSync } from "node:fs";

const args = process.argv.slice(2);
if (args.length < 2) {
  console.error("usage: node screenshot.mjs URL OUT.png [--width W] [--height H] [--min-s S] [--timeout-s T]");
  process.exit(2);
}
const [url, out] = args;
const opt = (name, dflt) => {
  const i = args.indexOf(name);
  return i >= 0 ? Number(args[i + 1]) : dflt;
};
const width = opt("--width", 1600);
const height = opt("--height", 1000);
const minS = opt("--min-s", 30);
const timeoutS = opt("--timeout-s", 240);
const executablePath = process.env.CHROMIUM || "/usr/bin/chromium";

const browser = await chromium.launch({
  executablePath,
  headless: true,
  args: [
    "--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader", "--ignore-gpu-blocklist",
  ],
});
let rc = 3;
try {
  const page = await browser.newPage({ viewport: { width, height } });
  page.on("pageerror", (e) => console.error(`page error: ${e.message}`));
  await page.goto(url, { waitUntil: "load", timeout: timeoutS * 1000 });
  const t0 = Date.now();
  let prev = null;
  let shot = null;
  while ((Date.now() - t0) / 1000 < timeoutS) {
    await page.waitForTimeout(5000);
    if ((Date.now() - t0) / 1000 < minS) continue;
    shot = await page.screenshot({ timeout: 180000 });
    if (prev !== null && Buffer.compare(prev, shot) === 0) {
      rc = 0;
      break;
    }
    prev = shot;
  }
  if (shot === null) shot = await page.screenshot({ timeout: 180000 });
  writeFileSync(out, shot);
  console.log(`${rc === 0 ? "settled" : "not settled"} after ${((Date.now() - t0) / 1000).toFixed(0)} s: ${out}`);
} catch (e) {
  console.error(`browser error: ${e}`);
  rc = 1;
} finally {
  await browser.close();
}
process.exit(rc);
