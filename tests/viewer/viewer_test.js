// The viewer page in a real browser (headless Chromium through puppeteer-core): it loads from a running
// hvr-server, shows a frame, a moved slider changes the displayed image, and that image is what a local
// `hvr render` of the page's request (same pose, camera, edit) gives, pixel for pixel.
// Usage: node viewer_test.js URL HVR AVATAR_FILE WORKDIR   (run by tests/viewer/run.sh)
"use strict";
const puppeteer = require("puppeteer-core");
const { execFileSync } = require("child_process");
const fs = require("fs");
const path = require("path");

const [url, hvr, avatarFile, work] = process.argv.slice(2);
const fail = (msg) => { console.error("FAIL: " + msg); process.exit(1); };

(async () => {
  const browser = await puppeteer.launch({
    executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
    headless: true,
    args: ["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"],
  });
  try {
    const page = await browser.newPage();
    page.on("pageerror", (e) => fail("page error: " + e.message));
    await page.goto(url, { waitUntil: "load" });
    const idle = (n) => page.waitForFunction((n) => window.hvrViewer && (window.hvrViewer.error || (window.hvrViewer.frames >= n && !window.hvrViewer.busy)),
                                             { timeout: 120000 }, n);
    await idle(1);
    const first = await page.evaluate(() => ({ error: window.hvrViewer.error, pixels: window.hvrViewer.pixels, req: window.hvrViewer.lastRequest }));
    if (first.error) fail("first frame: " + first.error);
    const size = first.req.frame.camera.width;
    console.log(`first frame ${size}x${size} shown, ${first.pixels.filter((v, i) => i % 4 === 3 && v > 0).length} foreground pixels`);

    // Move the index finger's curl slider as a user drags it.
    await page.$eval("#curl-index", (el) => { el.value = "1.4"; el.dispatchEvent(new Event("input", { bubbles: true })); });
    await idle(2);
    const second = await page.evaluate(() => ({ error: window.hvrViewer.error, pixels: window.hvrViewer.pixels, req: window.hvrViewer.lastRequest,
                                                shown: window.hvrViewer.frames }));
    if (second.error) fail("after the slider: " + second.error);
    const curl = second.req.frame.pose.handPose.slice(0, 9).filter((v, i) => i % 3 === 2);
    if (Math.abs(curl[1] - 1.4 * 1.15) > 1e-6) fail("the request does not carry the slider's curl: " + JSON.stringify(curl));
    let changed = 0;
    for (let i = 0; i < first.pixels.length; ++i) if (Math.abs(first.pixels[i] - second.pixels[i]) > 8) ++changed;
    console.log(`after moving the index curl slider: ${changed} channel values changed by more than 8/255`);
    if (changed < 200) fail("the displayed image did not change with the slider");

    // The same request rendered locally by hvr render.
    const q = second.req, c = q.frame.camera, R = c.rotation;
    fs.writeFileSync(path.join(work, "pose.json"), JSON.stringify({ convention: "flat", global_orient: q.frame.pose.globalOrient,
                                                                    hand_pose: q.frame.pose.handPose, transl: q.frame.pose.transl,
                                                                    transl_origin: q.frame.pose.translOrigin }));
    fs.writeFileSync(path.join(work, "camera.json"), JSON.stringify({ fx: c.fx, fy: c.fy, cx: c.cx, cy: c.cy, width: c.width, height: c.height,
                                                                      R: [R.slice(0, 3), R.slice(3, 6), R.slice(6, 9)], t: c.translation }));
    const png = path.join(work, "direct.png");
    execFileSync(hvr, ["render", "--avatar", avatarFile, "--pose", path.join(work, "pose.json"), "--camera", path.join(work, "camera.json"),
                       "--sampling", "fast", "--light-scale", String(q.options.edit.lightScale),
                       "--albedo-shift", q.options.edit.albedoShift.join(","), "--out", path.join(work, "direct.exr"), "--png", png],
                 { stdio: ["ignore", "inherit", "inherit"] });
    const direct = await page.evaluate(async (b64) => {
      const bmp = await createImageBitmap(await (await fetch("data:image/png;base64," + b64)).blob());
      const cv = document.createElement("canvas");
      cv.width = bmp.width;
      cv.height = bmp.height;
      const g = cv.getContext("2d");
      g.drawImage(bmp, 0, 0);
      return Array.from(g.getImageData(0, 0, bmp.width, bmp.height).data);
    }, fs.readFileSync(png).toString("base64"));
    if (direct.length !== second.pixels.length) fail(`direct render has ${direct.length / 4} pixels, the page ${second.pixels.length / 4}`);
    let maxDiff = 0, differ = 0;
    for (let i = 0; i < direct.length; ++i) {
      const d = Math.abs(direct[i] - second.pixels[i]);
      maxDiff = Math.max(maxDiff, d);
      if (d) ++differ;
    }
    console.log(`displayed frame against hvr render of the same request: ${differ} of ${direct.length} values differ, max ${maxDiff}/255`);
    if (maxDiff > 1) fail("the displayed frame is not the direct render of its pose");
    if (process.env.HVR_VIEWER_SCREENSHOT) await page.screenshot({ path: process.env.HVR_VIEWER_SCREENSHOT });
    console.log("viewer test passed");
  } finally {
    await browser.close();
  }
})().catch((e) => fail(String(e && e.stack || e)));
