// The browser demo: the page's controls, one stream at a time from the chosen
// source (microphone, the shipped sample, a file), the figure playing the
// poses in step with the audio, and the instruments (state, latency, level,
// loudness against hand speed, messages). `window.recellDemo` exposes the
// page's state to people in the console and to the browser tests.

import { OrbitControls } from '../vendor/three/OrbitControls.js';
import { toBvh } from './bvh.js';
import { LevelMeter, StripChart } from './charts.js';
import { Figure, Rig, Stage } from './figure.js';
import { openMicrophone, playDelayed, readRecording, SourceError } from './sources.js';
import { RecentWindow } from './timeline.js';
import { parseTranscript, TranscriptError } from './transcript.js';

const SAMPLE = {
  audio: 'samples/acoustic_corpus.wav',
  words: 'samples/acoustic_corpus.TextGrid',
  about: '(27 s of a real voice, with its words)',
};
// On top of the model's latency: the server's and the network's, so that a
// recording played back this much later meets its poses.
const SYNC_MARGIN_SECONDS = 0.2;
const STATS_SECONDS = 5;
// The wrists of the GENEA skeleton, or of a retargeted rig (LeftHand, mixamorig:LeftHand).
const WRIST_NAMES = [/^b_l_wrist$|LeftHand$/, /^b_r_wrist$|RightHand$/];

const $ = (id) => document.getElementById(id);
const ui = {
  form: $('form'),
  start: $('start'),
  stop: $('stop'),
  download: $('download'),
  audioFile: $('audio-file'),
  wordsFile: $('words-file'),
  fileFields: $('file-fields'),
  model: $('model'),
  character: $('character'),
  server: $('server'),
  token: $('token'),
  state: $('state'),
  session: $('session'),
  latency: $('latency'),
  added: $('added'),
  frames: $('frames'),
  messages: $('messages'),
  sync: $('sync'),
};

const demo = {
  state: 'loading',
  model: null,
  ready: null,
  poses: [], // as received: {frame, time, root, rotations, arrival}
  outOfOrder: 0,
  wrists: [], // per frame: both wrists' world positions, cm
  messages: [],
  closed: null,
  runs: 0,
};
window.recellDemo = demo;

const params = new URLSearchParams(location.search);
let base;
try {
  base = new URL(params.get('server') ?? location.origin).origin;
} catch {
  base = location.origin;
  say('error', `?server=${params.get('server')} is not a URL; using ${base}`);
}
ui.server.value = base;
ui.token.value = params.get('token') ?? '';

const stage = new Stage($('figure'), OrbitControls);
const meter = new LevelMeter($('meter'));
const chart = new StripChart($('chart'));
$('sample-about').textContent = SAMPLE.about;
demo.figureBox = () => stage.figureBox();
demo.receivedPoses = () => demo.poses.map(({ frame, time, root, rotations }) => ({ frame, time, root, rotations: [...rotations] }));

let figure = null;
let measuring = null; // a second rig for the hand speed of every received frame
let wrists = []; // the wrists' joint names on the skeleton shown
let run = null; // the stream in progress, or the last one (its poses stay on show)
let dropped = null; // files dropped on the page: {audio, words}

function say(kind, text) {
  demo.messages.push({ kind, text });
  const item = document.createElement('li');
  item.className = kind;
  item.textContent = text;
  ui.messages.prepend(item);
  while (ui.messages.children.length > 8) ui.messages.lastChild.remove();
}

function setState(state, text = state) {
  demo.state = state;
  ui.state.textContent = text;
  const busy = state === 'connecting' || state === 'streaming' || state === 'finishing';
  ui.start.disabled = busy || !demo.model;
  ui.stop.disabled = !busy;
  ui.download.disabled = busy || demo.poses.length === 0;
}

function useSkeleton(skeleton) {
  figure = new Figure(skeleton);
  measuring = new Rig(skeleton);
  wrists = WRIST_NAMES.map((pattern) => skeleton.joints.find((joint) => pattern.test(joint.name))?.name);
  stage.show(figure);
}

/** "34 frames (1.13 s)": how far a model's poses trail their audio. */
function latencyText(frames, fps) {
  return `${frames} frames (${(frames / fps).toFixed(2)} s)`;
}

/** The models the server serves (GET /v1/model `models`), the default first and chosen. */
function listModels(models) {
  for (const model of models) {
    const option = document.createElement('option');
    option.value = model.name;
    option.textContent = `${model.name} (${(model.latency_frames / model.fps).toFixed(2)} s behind the voice)`;
    ui.model.append(option);
  }
}

/** The /v1/model entry of the model chosen. */
function chosenModel() {
  return (demo.model.models ?? [demo.model]).find((model) => model.name === ui.model.value) ?? demo.model;
}

function showChosenModel() {
  const model = chosenModel();
  ui.latency.textContent = latencyText(model.latency_frames, model.fps);
}

/** The characters: the model's own figure, then each rig the server offers (GET /v1/model `targets`). */
function listCharacters(targets) {
  for (const target of targets) {
    const option = document.createElement('option');
    option.value = target.name;
    option.textContent = `${target.name} (retargeted, ${target.joints} joints)`;
    ui.character.append(option);
  }
}

async function loadModel() {
  try {
    const response = await fetch(new URL('/v1/model', base), { cache: 'no-store' });
    if (!response.ok) throw new Error(`HTTP ${response.status}`);
    demo.model = await response.json();
  } catch (error) {
    setState('unreachable', 'server unreachable');
    say('error', `the server at ${base} cannot be reached (${error.message}); start it with \`recell serve\` and reload`);
    return;
  }
  useSkeleton(demo.model.skeleton);
  listModels(demo.model.models ?? [demo.model]);
  listCharacters(demo.model.targets ?? []);
  showChosenModel();
  setState('idle', `ready: model “${demo.model.name}”`);
}

function chosenSource() {
  return new FormData(ui.form).get('source');
}

async function fetchBytes(path) {
  const response = await fetch(path);
  if (!response.ok) throw new SourceError(`${path}: HTTP ${response.status}`);
  return response.arrayBuffer();
}

/**
 * What the chosen source will send: {kind, rate, channels, encoding, words, recording? | microphone?}.
 * The microphone posts its chunks to `port` (the stream worker's; audio before the session is
 * ready is not sent: the stream's clock starts at its first chunk).
 */
async function prepareSource(context, port) {
  const kind = chosenSource();
  if (kind === 'mic') {
    const microphone = await openMicrophone(demo.model.model_sample_rate, port);
    return { kind, microphone, rate: microphone.rate, channels: 1, encoding: 'pcm_s16le', words: [] };
  }
  if (kind === 'sample') {
    const [audio, words] = await Promise.all([fetchBytes(SAMPLE.audio), fetchBytes(SAMPLE.words)]);
    const name = SAMPLE.audio.split('/').pop();
    const recording = await readRecording(name, audio, context);
    return { kind, recording, ...recording, words: parseTranscript(SAMPLE.words, new TextDecoder().decode(words)) };
  }
  const audioFile = dropped?.audio ?? ui.audioFile.files[0];
  const wordsFile = dropped?.words ?? ui.wordsFile.files[0];
  if (!audioFile) throw new SourceError('pick a recording (or drop one on the page) first');
  const words = wordsFile ? parseTranscript(wordsFile.name, await wordsFile.text()) : [];
  const recording = await readRecording(audioFile.name, await audioFile.arrayBuffer(), context);
  return { kind, recording, ...recording, words };
}

/** Epoch milliseconds from the stream worker, on this page's performance clock. */
const local = (epochMs) => epochMs - performance.timeOrigin;

/** One stream: the worker that carries it, the poses received, the playout clock. */
class Run {
  constructor(source, context) {
    this.source = source;
    this.context = context;
    this.worker = new Worker(new URL('./stream-worker.js', import.meta.url), { type: 'module' });
    this.stopSource = () => {};
    this.stopPlayback = () => {};
    this.stored = [];
    this.addedWindow = new RecentWindow(STATS_SECONDS);
    this.startedAt = null;
    this.delaySeconds = 0;
    this.fps = 30;
    this.ending = false;
    this.closed = null; // why the stream closed, once it has
  }

  /** Ends what the run holds: its source, worker, playback and audio context. */
  dispose() {
    this.stopSource();
    this.stopPlayback();
    this.worker.terminate();
    this.context.close();
  }

  /** The audio-clock frame the figure shows now: the audio's, `delaySeconds` ago. */
  playoutFrame(now = performance.now()) {
    if (this.startedAt === null) return null;
    return ((now - this.startedAt) / 1000 - this.delaySeconds) * this.fps;
  }
}

function receive(pose) {
  const expected = demo.poses.length;
  if (pose.frame !== expected) demo.outOfOrder++;
  pose.arrival = local(pose.arrival);
  demo.poses.push(pose);
  const stored = measuring.store(pose);
  run.stored[pose.frame] = stored;
  measuring.pose(stored);
  const at = wrists.map((name) => measuring.position(name).toArray());
  const previous = demo.wrists[demo.wrists.length - 1];
  demo.wrists.push(at.flat());
  if (previous) {
    let speed = 0;
    for (let w = 0; w < 2; w++) {
      speed += Math.hypot(...at[w].map((v, k) => v - previous[3 * w + k])) * run.fps;
    }
    chart.addSpeed(pose.frame, speed);
  }
  if (pose.addedMs !== null) run.addedWindow.add(pose.addedMs, pose.arrival);
}

function showStats() {
  ui.frames.textContent = String(demo.poses.length);
  const p50 = run?.addedWindow.percentile(50);
  const p99 = run?.addedWindow.percentile(99);
  if (p50 !== null && p50 !== undefined) ui.added.textContent = `${p50.toFixed(0)} ms / ${p99.toFixed(0)} ms`;
}

function finish(summary) {
  run.closed = summary;
  run.stopSource();
  if (summary.kind !== 'ended') run.stopPlayback();
  demo.closed = summary;
  const covered = run.startedAt !== null ? ` (${demo.poses.length} frames for ${summary.audioSeconds.toFixed(1)} s of audio)` : '';
  if (summary.kind === 'ended') {
    say('info', `done${covered}`);
    setState('done', 'done');
  } else if (summary.kind === 'going_away') {
    say('warning', `${summary.message}${covered}`);
    setState('stopped', 'the server shut down');
  } else {
    say('error', summary.message);
    setState('failed', summary.kind === 'refused' ? 'refused' : 'failed');
  }
  showStats();
}

function ready(message) {
  demo.ready = message;
  run.fps = message.fps;
  run.delaySeconds = message.latency_frames / message.fps + SYNC_MARGIN_SECONDS;
  ui.session.textContent = message.session;
  ui.latency.textContent = `${latencyText(message.latency_frames, message.fps)}, model “${message.model}”`;
  useSkeleton(message.skeleton);
  const { source } = run;
  if (source.microphone) {
    ui.sync.textContent = `the figure trails your voice by ${run.delaySeconds.toFixed(2)} s (the model looks ${(message.latency_frames / message.fps).toFixed(2)} s ahead)`;
  } else {
    const { rate, channels, encoding, bytes, name } = source.recording;
    run.worker.postMessage({ type: 'recording', recording: { rate, channels, encoding, bytes } });
    ui.sync.textContent = `${name}: played ${run.delaySeconds.toFixed(2)} s late, in step with its poses`;
  }
  setState('streaming', `streaming (${source.microphone ? 'microphone' : source.recording.name})`);
}

/** The first audio went out: the playout clock starts, and a recording's playback with it. */
function started(at) {
  run.startedAt = local(at);
  if (run.source.recording) {
    const wait = run.startedAt / 1000 + run.delaySeconds - performance.now() / 1000;
    run.stopPlayback = playDelayed(run.context, run.source.recording.playback, Math.max(0, wait));
  }
}

function listen(current) {
  current.worker.onmessage = ({ data }) => {
    if (current !== run) return;
    switch (data.type) {
      case 'ready':
        return ready(data.ready);
      case 'started':
        return started(data.at);
      case 'pose':
        return receive(data.pose);
      case 'audio':
        meter.show(data.level);
        data.loudness.forEach(([frame, db]) => chart.addLoudness(frame, db));
        return undefined;
      case 'warning':
        return say('warning', `${data.warning.code}: ${data.warning.message}`);
      case 'ending':
        current.ending = true;
        return setState('finishing', 'finishing: the last second of poses');
      case 'closed':
        return finish(data.summary);
      default:
        return undefined;
    }
  };
  current.worker.onerror = (event) => {
    event.preventDefault();
    if (current === run && !current.closed) finish({ kind: 'failed', message: `the stream worker failed: ${event.message}` });
  };
}

async function start() {
  if ((run && !run.closed) || !demo.model) return;
  run?.dispose();
  run = null;
  dropped = chosenSource() === 'file' ? dropped : null;
  demo.poses = [];
  demo.wrists = [];
  demo.outOfOrder = 0;
  demo.closed = null;
  demo.runs++;
  chart.clear();
  ui.added.textContent = '–';
  ui.session.textContent = '–';
  setState('connecting', 'connecting…');
  const context = new AudioContext();
  const channel = new MessageChannel();
  let source;
  try {
    source = await prepareSource(context, channel.port1);
  } catch (error) {
    context.close();
    say('error', error instanceof SourceError || error instanceof TranscriptError ? error.message : `cannot read the input: ${error.message}`);
    setState('idle', 'ready');
    return;
  }
  run = new Run(source, context);
  listen(run);
  if (source.microphone) {
    run.stopSource = () => source.microphone.stop();
    run.worker.postMessage({ type: 'microphone', port: channel.port2 }, [channel.port2]);
  }
  run.worker.postMessage({
    type: 'open',
    base,
    token: ui.token.value.trim(),
    start: {
      sample_rate: source.rate,
      encoding: source.encoding,
      channels: source.channels,
      transcript: source.words.length > 0,
      model: ui.model.value,
      ...(ui.character.value ? { target: ui.character.value } : {}),
    },
    words: source.words,
  });
}

function stop() {
  if (!run || run.closed) return;
  if (run.ending || demo.state === 'connecting') run.worker.postMessage({ type: 'abort' });
  else run.worker.postMessage({ type: 'end' });
}

function render() {
  requestAnimationFrame(render);
  if (run && figure) {
    const frame = run.playoutFrame();
    if (frame !== null && run.stored.length) {
      const whole = Math.max(0, Math.min(Math.floor(frame), run.stored.length - 1));
      const a = run.stored[whole];
      const b = run.stored[whole + 1];
      if (a) figure.pose(a, b ?? a, b ? Math.max(0, Math.min(1, frame - whole)) : 0);
      chart.draw(Math.max(0, frame));
    }
    showStats();
  }
  stage.render();
}

function download() {
  if (!demo.ready || demo.poses.length === 0) return;
  const text = toBvh(demo.ready.skeleton, demo.ready.fps, demo.poses);
  const link = document.createElement('a');
  link.href = URL.createObjectURL(new Blob([text], { type: 'text/plain' }));
  link.download = `recell-${demo.ready.session}.bvh`;
  link.click();
  setTimeout(() => URL.revokeObjectURL(link.href), 10_000);
}

function takeDropped(files) {
  const audio = files.find((file) => !/\.(tsv|textgrid)$/i.test(file.name));
  const words = files.find((file) => /\.(tsv|textgrid)$/i.test(file.name));
  if (!audio) {
    say('error', 'drop a recording (a transcript may come with it)');
    return;
  }
  dropped = { audio, words };
  ui.form.querySelector('input[value="file"]').checked = true;
  showFileFields();
  say('info', `dropped: ${audio.name}${words ? ` with ${words.name}` : ''}; press Start`);
}

function showFileFields() {
  ui.fileFields.hidden = chosenSource() !== 'file';
}

ui.form.addEventListener('submit', (event) => {
  event.preventDefault();
  start();
});
ui.form.addEventListener('change', (event) => {
  if (event.target.type === 'file') dropped = null;
  showFileFields();
});
ui.model.addEventListener('change', showChosenModel);
ui.stop.addEventListener('click', stop);
ui.download.addEventListener('click', download);
document.body.addEventListener('dragover', (event) => {
  event.preventDefault();
  document.body.classList.add('dragging');
});
document.body.addEventListener('dragleave', () => document.body.classList.remove('dragging'));
document.body.addEventListener('drop', (event) => {
  event.preventDefault();
  document.body.classList.remove('dragging');
  takeDropped([...event.dataTransfer.files]);
});

showFileFields();
setState('loading', 'loading the model…');
render();
loadModel();
