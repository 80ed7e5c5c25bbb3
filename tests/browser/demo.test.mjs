// End-to-end tests of the browser demo (web/) in headless Chromium, against a
// real `recell serve` on 127.0.0.1: the fake microphone playing a real
// recording, a WAV through the file input compared frame by frame with
// `recell generate`, and the failures a user meets (a wrong API key, a full
// server, a server stopped mid-stream), and the page served by a plain static
// server talking to recell on another origin. Screenshots go to $BROWSER_ARTIFACTS
// (default: target/browser-artifacts).
//
//   cd tests/browser && npm ci && RECELL_BIN=../../target/release/recell npm test
//
// RECELL_BIN is resolved from the directory the tests are started in. Every
// test, and the server start, has a time limit, so a hang fails with a message.

import assert from 'node:assert/strict';
import { spawn, execFileSync } from 'node:child_process';
import { existsSync, mkdirSync, mkdtempSync, readFileSync, rmSync, writeFileSync } from 'node:fs';
import { createServer } from 'node:http';
import { tmpdir } from 'node:os';
import { dirname, join, resolve } from 'node:path';
import { after, before, test } from 'node:test';
import { fileURLToPath } from 'node:url';
import { chromium } from 'playwright-core';
import { PNG } from 'pngjs';

const here = dirname(fileURLToPath(import.meta.url));
const root = resolve(here, '../..');
const recell = process.env.RECELL_BIN ? resolve(process.env.RECELL_BIN) : resolve(root, 'target/release/recell');
const artifacts = resolve(root, process.env.BROWSER_ARTIFACTS ?? 'target/browser-artifacts');
const microphoneWav = resolve(root, 'web/samples/acoustic_corpus.wav');
const mary = resolve(root, 'tests/data/speech/mary.wav');
const maryWords = resolve(root, 'tests/data/speech/mary.TextGrid');
const WAIT = { timeout: 60_000 };
const LIMIT = { timeout: 240_000 }; // for each test and hook: its waits plus a server start or two
const SERVER_START_LIMIT_MS = 90_000;

if (!existsSync(recell)) throw new Error(`no recell binary at ${recell} (set RECELL_BIN, or build it with cargo build --release)`);

mkdirSync(artifacts, { recursive: true });

/** A `recell serve` on a free port; resolves once it prints its URL. */
function serve(...flags) {
  const child = spawn(recell, ['serve', '--addr', '127.0.0.1:0', ...flags], { cwd: root, stdio: ['ignore', 'pipe', 'pipe'] });
  let log = '';
  child.stderr.on('data', (chunk) => (log += chunk));
  return new Promise((resolvePromise, reject) => {
    const fail = (why) => {
      clearTimeout(limit);
      child.kill('SIGKILL');
      reject(new Error(`recell serve ${why}:\n${log}`));
    };
    const limit = setTimeout(() => fail(`printed no address within ${SERVER_START_LIMIT_MS / 1000} s`), SERVER_START_LIMIT_MS);
    let out = '';
    child.stdout.on('data', (chunk) => {
      out += chunk;
      const match = out.match(/at (http:\/\/[^/\s]+)\//);
      if (match) {
        clearTimeout(limit);
        child.off('exit', exited);
        resolvePromise({ child, url: match[1], log: () => log });
      }
    });
    const exited = (code) => fail(`exited (${code}) before serving`);
    child.on('error', (error) => fail(`could not be started (${recell}): ${error.message}`));
    child.on('exit', exited);
  });
}

const CONTENT_TYPES = { '.html': 'text/html', '.js': 'text/javascript', '.css': 'text/css', '.svg': 'image/svg+xml', '.wav': 'audio/wav' };

/** web/ from a plain static file server (no recell in it); resolves with its origin. */
function staticServer() {
  const web = resolve(root, 'web');
  const server = createServer((request, response) => {
    const path = new URL(request.url, 'http://x').pathname;
    const file = resolve(web, `.${path === '/' ? '/index.html' : decodeURIComponent(path)}`);
    try {
      if (!file.startsWith(web)) throw new Error('outside web/');
      const body = readFileSync(file);
      response.writeHead(200, { 'content-type': CONTENT_TYPES[file.slice(file.lastIndexOf('.'))] ?? 'application/octet-stream' });
      response.end(body);
    } catch {
      response.writeHead(404).end();
    }
  });
  return new Promise((done) => server.listen(0, '127.0.0.1', () => done({ server, url: `http://127.0.0.1:${server.address().port}` })));
}

function stopServer(server) {
  if (server.child.exitCode !== null) return Promise.resolve();
  return new Promise((done) => {
    server.child.on('exit', () => done());
    server.child.kill('SIGINT');
  });
}

let browser;
let profile;
let shared; // the server of the tests that need no flags of their own

const CHROMIUM = {
  executablePath: process.env.CHROMIUM ?? '/usr/bin/chromium',
  headless: true,
  args: ['--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run', '--disable-background-networking', '--disable-component-update', '--disable-sync'],
};

before(async () => {
  const starting = serve();
  profile = mkdtempSync(join(tmpdir(), 'recell-chromium-'));
  browser = await chromium.launchPersistentContext(profile, {
    executablePath: CHROMIUM.executablePath,
    headless: true,
    viewport: { width: 1280, height: 800 },
    acceptDownloads: true,
    args: [
      ...CHROMIUM.args,
      '--autoplay-policy=no-user-gesture-required',
      '--use-fake-ui-for-media-stream',
      '--use-fake-device-for-media-stream',
      `--use-file-for-fake-audio-capture=${microphoneWav}`,
    ],
  });
  shared = await starting;
}, LIMIT);

after(async () => {
  await browser?.close();
  if (shared) await stopServer(shared);
  rmSync(profile, { recursive: true, force: true });
}, LIMIT);

/** A page of the demo, with everything it reports as an error collected. */
async function openDemo(url) {
  const page = await browser.newPage();
  const problems = [];
  page.on('console', (message) => message.type() === 'error' && problems.push(`console: ${message.text()}`));
  page.on('pageerror', (error) => problems.push(`page error: ${error.message}`));
  page.on('response', (response) => response.status() >= 400 && problems.push(`HTTP ${response.status()} ${response.url()}`));
  page.on('requestfailed', (request) => problems.push(`failed request ${request.url()}`));
  await page.goto(url);
  await page.waitForFunction(() => window.recellDemo?.state === 'idle', null, WAIT);
  return { page, problems };
}

const demoState = (page) => page.evaluate(() => window.recellDemo.state);
const frameCount = (page) => page.evaluate(() => window.recellDemo.poses.length);

async function waitForFrames(page, frames) {
  await page.waitForFunction((n) => window.recellDemo.poses.length >= n, frames, WAIT);
}

async function waitForState(page, states) {
  await page.waitForFunction((wanted) => wanted.includes(window.recellDemo.state), states, WAIT);
}

async function messages(page) {
  return page.evaluate(() => window.recellDemo.messages.map((m) => `${m.kind}: ${m.text}`).join('\n'));
}

/** Pixels that differ between two PNG screenshots of the same size. */
function differingPixels(a, b) {
  const [first, second] = [PNG.sync.read(a), PNG.sync.read(b)];
  assert.equal(first.data.length, second.data.length);
  let count = 0;
  for (let i = 0; i < first.data.length; i += 4) {
    const delta = Math.abs(first.data[i] - second.data[i]) + Math.abs(first.data[i + 1] - second.data[i + 1]) + Math.abs(first.data[i + 2] - second.data[i + 2]);
    if (delta > 24) count++;
  }
  return count;
}

/** The motion lines of a BVH file as numbers. */
function motion(text) {
  const lines = text.trim().split('\n');
  const first = lines.findIndex((line) => line.startsWith('Frame Time:')) + 1;
  return lines.slice(first).map((line) => line.trim().split(/\s+/).map(Number));
}

/** Two BVH files have the same frames, value by value, to 1e-3. */
function assertSameMotion(path, expectedPath) {
  const [got, want] = [motion(readFileSync(path, 'utf8')), motion(readFileSync(expectedPath, 'utf8'))];
  assert.equal(got.length, want.length, `${path} has as many frames as ${expectedPath}`);
  got.forEach((line, i) => {
    assert.equal(line.length, want[i].length);
    const worst = Math.max(...line.map((v, k) => Math.abs(v - want[i][k])));
    assert.ok(worst < 1e-3, `BVH frame ${i}: differs by ${worst}`);
  });
}

test('the microphone streams and the figure gestures, with no error on the page', LIMIT, async () => {
  const { page, problems } = await openDemo(shared.url);
  await page.click('#start');
  await waitForFrames(page, 150);
  const state = await page.evaluate(() => ({
    frames: window.recellDemo.poses.map((pose) => pose.frame),
    outOfOrder: window.recellDemo.outOfOrder,
    wrists: window.recellDemo.wrists,
    session: window.recellDemo.ready.session,
  }));
  assert.equal(state.outOfOrder, 0);
  assert.deepEqual(state.frames, state.frames.map((_, i) => i), 'frames 0, 1, 2, ... in order');
  const travel = Math.max(...[0, 1, 2, 3, 4, 5].map((k) => {
    const values = state.wrists.map((w) => w[k]);
    return Math.max(...values) - Math.min(...values);
  }));
  assert.ok(travel > 3, `the wrists moved (largest range ${travel.toFixed(1)} cm)`);
  assert.match(await page.textContent('#session'), new RegExp(state.session));
  const box = await page.evaluate(() => window.recellDemo.figureBox());
  assert.ok(box.width > 50 && box.height > 100, `the figure is on screen: ${JSON.stringify(box)}`);
  const first = await page.screenshot({ clip: box });
  await page.waitForTimeout(1000); // the two pictures must be a second apart
  const second = await page.screenshot({ clip: box });
  writeFileSync(join(artifacts, 'microphone-1.png'), first);
  writeFileSync(join(artifacts, 'microphone-2.png'), second);
  await page.screenshot({ path: join(artifacts, 'demo.png') });
  const changed = differingPixels(first, second);
  assert.ok(changed > 200, `the figure moved on screen (${changed} pixels changed)`);
  assert.match(await page.textContent('#added'), /ms \/ \d+ ms/);
  await page.click('#stop');
  await waitForState(page, ['done']);
  assert.deepEqual(problems, []);
  await page.close();
});

for (const model of ['default', 'low-latency']) {
  test(`with model ${model}, a WAV from the file input gets exactly the frames of \`recell generate\`, and downloads as a BVH`, LIMIT, async () => {
    const scratch = mkdtempSync(join(tmpdir(), 'recell-browser-'));
    try {
      const { page, problems } = await openDemo(shared.url);
      const bundle = resolve(root, 'models', model);
      const served = await (await fetch(`${shared.url}/v1/model`)).json();
      const latency = served.models.find((entry) => entry.name === model).latency_frames;
      await page.selectOption('#model', model);
      assert.match(await page.textContent('#latency'), new RegExp(`^${latency} frames `), 'the chosen model\'s latency, before the start');
      await page.check('input[value="file"]');
      await page.setInputFiles('#audio-file', mary);
      await page.setInputFiles('#words-file', maryWords);
      await page.click('#start');
      await waitForState(page, ['done']);
      const ready = await page.evaluate(() => window.recellDemo.ready);
      assert.equal(ready.model, model);
      assert.equal(ready.latency_frames, latency);
      assert.match(await page.textContent('#latency'), new RegExp(`^${latency} frames .*${model}`));
      const received = await page.evaluate(() => window.recellDemo.receivedPoses());
      const offline = join(scratch, 'mary.jsonl');
      execFileSync(recell, ['generate', mary, '--words', maryWords, '--bundle', bundle, '--format', 'jsonl', '-o', offline], { cwd: root });
      const expected = readFileSync(offline, 'utf8').trim().split('\n').map((line) => JSON.parse(line));
      assert.equal(received.length, expected.length, 'as many frames as offline generation');
      received.forEach((pose, i) => {
        assert.equal(pose.frame, expected[i].frame);
        const got = [...pose.root, ...pose.rotations];
        const want = [...expected[i].root, ...expected[i].rotations.flat()];
        assert.equal(got.length, want.length);
        const worst = Math.max(...got.map((v, k) => Math.abs(v - want[k])));
        assert.ok(worst < 1e-3, `frame ${i}: differs by ${worst}`);
      });
      const [download] = await Promise.all([page.waitForEvent('download'), page.click('#download')]);
      const bvh = join(scratch, 'download.bvh');
      await download.saveAs(bvh);
      const offlineBvh = join(scratch, 'mary.bvh');
      execFileSync(recell, ['generate', mary, '--words', maryWords, '--bundle', bundle, '-o', offlineBvh], { cwd: root });
      assertSameMotion(bvh, offlineBvh);
      execFileSync(recell, ['bvh-info', bvh], { cwd: root }); // and recell reads it back
      assert.deepEqual(problems, []);
      await page.close();
    } finally {
      rmSync(scratch, { recursive: true, force: true });
    }
  });
}

for (const [character, rigFile, armJoint] of [
  ['unity-apose', 'unity-apose.bvh', 'LeftUpperArm'],
  ['mixamo-blender', 'mixamo-blender.glb', 'mixamorig:LeftArm'],
]) {
  test(`a character on another rig (${rigFile}) streams the poses retargeted, and downloads as \`recell generate --target\` writes`, LIMIT, async () => {
    const scratch = mkdtempSync(join(tmpdir(), 'recell-browser-'));
    try {
      const { page, problems } = await openDemo(shared.url);
      await page.selectOption('#character', character);
      await page.check('input[value="file"]');
      await page.setInputFiles('#audio-file', mary);
      await page.click('#start');
      await waitForState(page, ['done']);
      const ready = await page.evaluate(() => window.recellDemo.ready);
      assert.equal(ready.target, character);
      assert.ok(ready.skeleton.joints.some((joint) => joint.name === armJoint), `the rig of ${rigFile}`);
      const box = await page.evaluate(() => window.recellDemo.figureBox());
      assert.ok(box.width > 50 && box.height > 100, `the character is on screen: ${JSON.stringify(box)}`);
      await page.screenshot({ path: join(artifacts, `character-${character}.png`) });
      const [download] = await Promise.all([page.waitForEvent('download'), page.click('#download')]);
      const bvh = join(scratch, 'download.bvh');
      await download.saveAs(bvh);
      const offlineBvh = join(scratch, `mary-${character}.bvh`);
      execFileSync(recell, ['generate', mary, '--target', resolve(root, 'models/rigs', rigFile), '-o', offlineBvh], { cwd: root });
      assertSameMotion(bvh, offlineBvh);
      assert.deepEqual(problems, []);
      await page.close();
    } finally {
      rmSync(scratch, { recursive: true, force: true });
    }
  });
}

test('a denied microphone is named, and the page stays usable', LIMIT, async () => {
  // A (fake) microphone, but no fake permission prompt: headless Chromium answers it with a denial.
  const denying = await chromium.launch({ ...CHROMIUM, args: [...CHROMIUM.args, '--use-fake-device-for-media-stream'] });
  try {
    const page = await denying.newPage();
    await page.goto(shared.url);
    await page.waitForFunction(() => window.recellDemo?.state === 'idle', null, WAIT);
    await page.click('#start');
    await page.waitForFunction(() => window.recellDemo.messages.length > 0, null, WAIT);
    assert.match(await messages(page), /microphone access was denied/);
    assert.equal(await page.isEnabled('#start'), true);
  } finally {
    await denying.close();
  }
});

test('a wrong API key is named, and the right one then streams', LIMIT, async () => {
  const server = await serve('--api-keys', 'opensesame');
  try {
    const { page } = await openDemo(server.url);
    await page.click('#connection summary');
    await page.fill('#token', 'wrong');
    await page.click('#start');
    await waitForState(page, ['failed']);
    assert.match(await messages(page), /unauthorized: the API key is not accepted/);
    await page.fill('#token', 'opensesame');
    await page.click('#start');
    await waitForFrames(page, 5);
    await page.click('#stop');
    await waitForState(page, ['done']);
    await page.screenshot({ path: join(artifacts, 'wrong-key-then-right.png') });
    await page.close();
  } finally {
    await stopServer(server);
  }
});

test('a full server says server_full, and the page streams once a slot is free', LIMIT, async () => {
  const server = await serve('--max-sessions', '1');
  try {
    const first = await openDemo(server.url);
    await first.page.click('#start');
    await waitForFrames(first.page, 1);
    const second = await openDemo(server.url);
    await second.page.click('#start');
    await waitForState(second.page, ['failed']);
    assert.match(await messages(second.page), /server_full/);
    await second.page.screenshot({ path: join(artifacts, 'server-full.png') });
    await first.page.click('#stop');
    await waitForState(first.page, ['done']);
    await second.page.click('#start');
    await waitForFrames(second.page, 5);
    await second.page.click('#stop');
    await waitForState(second.page, ['done']);
    await first.page.close();
    await second.page.close();
  } finally {
    await stopServer(server);
  }
});

test('a server stopped mid-stream is reported, the poses kept, and the page stays usable', LIMIT, async () => {
  const server = await serve();
  const { page } = await openDemo(server.url);
  await page.click('#start');
  await waitForFrames(page, 10);
  await stopServer(server);
  await waitForState(page, ['stopped']);
  assert.match(await messages(page), /the server shut down/);
  assert.ok((await frameCount(page)) >= 10);
  assert.equal(await page.isEnabled('#download'), true);
  await page.screenshot({ path: join(artifacts, 'server-stopped.png') });
  await page.click('#start');
  await waitForState(page, ['failed']);
  assert.match(await messages(page), /cannot be reached/);
  assert.equal(await page.isEnabled('#start'), true);
  assert.equal(await demoState(page), 'failed');
  await page.close();
});

test('the page from a static server plays the sample through recell on another origin, on a narrow window, from the keyboard', LIMIT, async () => {
  const web = await staticServer();
  const server = await serve('--allowed-origins', web.url);
  try {
    const { page, problems } = await openDemo(`${web.url}/?server=${encodeURIComponent(server.url)}`);
    await page.setViewportSize({ width: 400, height: 860 });
    const canvas = await page.locator('#figure').boundingBox();
    assert.ok(canvas.width <= 400 && canvas.height > 200, `the figure fits a narrow window: ${JSON.stringify(canvas)}`);
    await page.focus('input[value="mic"]');
    await page.keyboard.press('ArrowDown'); // radio buttons move with the arrow keys: the sample
    assert.equal(await page.isChecked('input[value="sample"]'), true);
    await page.focus('#start');
    await page.keyboard.press('Enter');
    await waitForFrames(page, 45);
    await page.screenshot({ path: join(artifacts, 'narrow-window.png'), fullPage: true });
    assert.equal(await page.evaluate(() => window.recellDemo.outOfOrder), 0);
    assert.match(await page.textContent('#state'), /streaming \(acoustic_corpus\.wav\)/);
    await page.click('#stop');
    await waitForState(page, ['done']);
    assert.deepEqual(problems, []);
    await page.close();
  } finally {
    await stopServer(server);
    web.server.close();
  }
});
