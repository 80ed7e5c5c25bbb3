// The stream's own thread (a dedicated worker): it owns the WebSocket, sends
// the audio (from the microphone's worklet through a MessagePort, or a
// recording paced on its own timer) and the words, and receives the poses,
// timing each one. Drawing the figure can take the page's main thread for a
// long frame (software WebGL does); none of that delays audio going out or
// poses coming in, or the latency measured on them.
//
// Page → worker: {type: 'open', base, token, start, words}, {type: 'microphone', port},
// {type: 'recording', recording}, {type: 'end'}, {type: 'abort'}.
// Worker → page: ready, pose (with addedMs), audio (level, loudness per frame), warning,
// started (when the first audio went out), end, closed. Times are epoch milliseconds.

import { StreamSession } from './session.js';
import { decibels, monoSamples, PacedSender } from './sources.js';
import { Timeline } from './timeline.js';

const epoch = (time = performance.now()) => performance.timeOrigin + time;
const post = (message, transfer = []) => self.postMessage(message, transfer);

let session = null;
let timeline = null;
let loudness = null;
let sender = null;
let format = null; // {encoding, channels}
let started = false;

/** Per-frame loudness of the audio sent, for the page's chart. */
class LoudnessTrack {
  constructor(rate, fps) {
    this.samplesPerFrame = rate / fps;
    this.frame = 0;
    this.bucket = [];
  }

  add(samples) {
    const frames = [];
    for (const sample of samples) {
      this.bucket.push(sample);
      if (this.bucket.length >= this.samplesPerFrame) {
        frames.push([this.frame++, decibels(this.bucket)]);
        this.bucket = [];
      }
    }
    return frames;
  }
}

function sendAudio(bytes) {
  if (!session?.ready || session.ended) return;
  session.sendAudio(bytes);
  const samples = monoSamples(bytes, format.encoding, format.channels);
  timeline.sent(samples.length);
  if (!started) {
    started = true;
    post({ type: 'started', at: epoch() });
  }
  post({ type: 'audio', level: decibels(samples), loudness: loudness.add(samples) });
}

function endInput() {
  sender?.stop();
  if (session && !session.ended) {
    session.end();
    timeline?.ended();
    post({ type: 'ending' });
  }
}

async function open({ base, token, start, words }) {
  session = new StreamSession({ base, token, start });
  format = { encoding: start.encoding, channels: start.channels };
  session.addEventListener('pose', ({ detail: pose }) => {
    const addedMs = timeline.addedLatency(pose.frame, pose.arrival);
    post({ type: 'pose', pose: { ...pose, arrival: epoch(pose.arrival), addedMs } }, [pose.rotations.buffer]);
  });
  session.addEventListener('warning', ({ detail }) => post({ type: 'warning', warning: detail }));
  session.addEventListener('end', ({ detail }) => post({ type: 'end', summary: detail }));
  session.addEventListener('closed', ({ detail }) => {
    sender?.stop();
    post({ type: 'closed', summary: { ...detail, audioSeconds: timeline?.audioSeconds ?? 0 } });
  });
  let ready;
  try {
    ready = await session.open();
  } catch {
    return; // `closed` says why
  }
  timeline = new Timeline(start.sample_rate, ready.latency_frames, ready.fps);
  loudness = new LoudnessTrack(start.sample_rate, ready.fps);
  session.sendWords(words);
  post({ type: 'ready', ready });
}

self.onmessage = ({ data }) => {
  switch (data.type) {
    case 'open':
      open(data);
      break;
    case 'microphone':
      data.port.onmessage = (event) => sendAudio(new Uint8Array(event.data));
      break;
    case 'recording':
      sender = new PacedSender(data.recording, sendAudio, endInput);
      sender.start();
      break;
    case 'end':
      endInput();
      break;
    case 'abort':
      sender?.stop();
      session?.abort();
      break;
    default:
      post({ type: 'warning', warning: { code: 'page', message: `unknown worker message ${data.type}` } });
  }
};
