// Where the page's audio comes from: the microphone (getUserMedia with the
// browser's echo cancellation, noise suppression and gain control off, an
// AudioContext at the model's rate so the browser itself resamples, and the
// pcm-worklet cutting 20 ms chunks), or a recording (a WAV's own samples sent
// unchanged, so the poses equal `recell generate`'s; any other format decoded
// by WebAudio), sent at real-time pace and played back delayed.

const CHUNK_SECONDS = 0.02;

export class SourceError extends Error {}

/** The level of samples in dB (RMS; 0 dB = full scale). */
export function decibels(samples) {
  let sum = 0;
  for (const sample of samples) sum += sample * sample;
  return 10 * Math.log10(sum / Math.max(1, samples.length) + 1e-12);
}

/** Mono float samples of a PCM chunk, for the level meter and the loudness chart. */
export function monoSamples(bytes, encoding, channels) {
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const width = encoding === 'pcm_s16le' ? 2 : 4;
  const frames = bytes.byteLength / (width * channels);
  const mono = new Float32Array(frames);
  for (let i = 0; i < frames; i++) {
    let sum = 0;
    for (let c = 0; c < channels; c++) {
      const at = (i * channels + c) * width;
      sum += width === 2 ? view.getInt16(at, true) / 32768 : view.getFloat32(at, true);
    }
    mono[i] = sum / channels;
  }
  return mono;
}

function microphoneError(error) {
  if (error.name === 'NotAllowedError' || error.name === 'SecurityError') {
    return new SourceError('microphone access was denied: allow the microphone for this page and start again');
  }
  if (error.name === 'NotFoundError' || error.name === 'OverconstrainedError') {
    return new SourceError('no microphone was found');
  }
  return new SourceError(`the microphone cannot be opened: ${error.message}`);
}

async function workletContext(rate) {
  const context = new AudioContext({ sampleRate: rate, latencyHint: 'interactive' });
  await context.audioWorklet.addModule(new URL('./pcm-worklet.js', import.meta.url));
  return context;
}

/**
 * The microphone, posting mono pcm_s16le chunks of 20 ms (ArrayBuffers) to `port`.
 * Resolves with {rate, stop()} once capture runs; `rate` is what `start` must declare.
 */
export async function openMicrophone(modelRate, port) {
  if (!navigator.mediaDevices?.getUserMedia) {
    throw new SourceError('this browser offers no microphone here (the page needs http://127.0.0.1, localhost or https)');
  }
  let stream;
  try {
    stream = await navigator.mediaDevices.getUserMedia({
      audio: { echoCancellation: false, noiseSuppression: false, autoGainControl: false, channelCount: 1 },
    });
  } catch (error) {
    throw microphoneError(error);
  }
  let context = await workletContext(modelRate);
  let input;
  try {
    input = context.createMediaStreamSource(stream);
  } catch {
    // Some browsers cannot resample a microphone into a context of another
    // rate: capture at the device's rate and let the server resample.
    await context.close();
    context = await workletContext(undefined);
    input = context.createMediaStreamSource(stream);
  }
  const chunker = new AudioWorkletNode(context, 'pcm-chunker', {
    processorOptions: { chunkFrames: Math.round(context.sampleRate * CHUNK_SECONDS) },
  });
  chunker.port.postMessage({ port }, [port]);
  const mute = context.createGain();
  mute.gain.value = 0; // keeps the graph pulled without playing the voice back
  input.connect(chunker).connect(mute).connect(context.destination);
  await context.resume();
  return {
    rate: context.sampleRate,
    stop() {
      stream.getTracks().forEach((track) => track.stop());
      chunker.disconnect();
      context.close();
    },
  };
}

function fourCC(view, at) {
  return String.fromCharCode(view.getUint8(at), view.getUint8(at + 1), view.getUint8(at + 2), view.getUint8(at + 3));
}

/** The PCM of a 16-bit or 32-bit-float WAV, exactly as stored; null for anything else. */
function readWav(buffer) {
  const view = new DataView(buffer);
  if (buffer.byteLength < 12 || fourCC(view, 0) !== 'RIFF' || fourCC(view, 8) !== 'WAVE') return null;
  let format = null;
  for (let at = 12; at + 8 <= buffer.byteLength; ) {
    const id = fourCC(view, at);
    const size = view.getUint32(at + 4, true);
    const body = at + 8;
    if (id === 'fmt ') {
      let tag = view.getUint16(body, true);
      if (tag === 0xfffe && size >= 26) tag = view.getUint16(body + 24, true);
      format = {
        tag,
        channels: view.getUint16(body + 2, true),
        rate: view.getUint32(body + 4, true),
        bits: view.getUint16(body + 14, true),
      };
    } else if (id === 'data' && format) {
      const encoding =
        format.tag === 1 && format.bits === 16 ? 'pcm_s16le' : format.tag === 3 && format.bits === 32 ? 'pcm_f32le' : null;
      if (!encoding) return null;
      const end = Math.min(buffer.byteLength, body + size);
      const frameBytes = (format.bits / 8) * format.channels;
      const length = end - body - ((end - body) % frameBytes);
      return { rate: format.rate, channels: format.channels, encoding, bytes: new Uint8Array(buffer, body, length) };
    }
    at = body + size + (size % 2);
  }
  return null;
}

/** Interleaved float32 little-endian bytes of a decoded AudioBuffer. */
function interleaved(audio) {
  const channels = audio.numberOfChannels;
  const out = new DataView(new ArrayBuffer(audio.length * channels * 4));
  const data = Array.from({ length: channels }, (_, c) => audio.getChannelData(c));
  for (let i = 0; i < audio.length; i++) {
    for (let c = 0; c < channels; c++) out.setFloat32((i * channels + c) * 4, data[c][i], true);
  }
  return new Uint8Array(out.buffer);
}

/**
 * A recording to stream: {name, rate, channels, encoding, bytes, seconds, playback: AudioBuffer}.
 * WAVs of 16-bit or float samples are sent as stored; other files as WebAudio decodes them.
 */
export async function readRecording(name, buffer, context) {
  const wav = readWav(buffer);
  let playback;
  try {
    playback = await context.decodeAudioData(buffer.slice(0));
  } catch {
    throw new SourceError(`${name}: not an audio file this browser can decode`);
  }
  const pcm = wav ?? { rate: playback.sampleRate, channels: playback.numberOfChannels, encoding: 'pcm_f32le', bytes: interleaved(playback) };
  const frameBytes = (pcm.encoding === 'pcm_s16le' ? 2 : 4) * pcm.channels;
  if (pcm.bytes.byteLength < frameBytes) throw new SourceError(`${name}: the recording holds no audio`);
  return { name, ...pcm, seconds: pcm.bytes.byteLength / frameBytes / pcm.rate, playback };
}

/** Sends a recording in 20 ms chunks at real-time pace on the wall clock. */
export class PacedSender {
  constructor(recording, onChunk, onDone) {
    this.recording = recording;
    this.onChunk = onChunk;
    this.onDone = onDone;
    const frameBytes = (recording.encoding === 'pcm_s16le' ? 2 : 4) * recording.channels;
    this.chunkBytes = Math.round(recording.rate * CHUNK_SECONDS) * frameBytes;
    this.bytesPerSecond = recording.rate * frameBytes;
    this.offset = 0;
    this.timer = null;
  }

  start() {
    this.startedAt = performance.now();
    this.timer = setInterval(() => this.#tick(), 5);
    this.#tick();
  }

  stop() {
    clearInterval(this.timer);
    this.timer = null;
  }

  #tick() {
    const due = ((performance.now() - this.startedAt) / 1000) * this.bytesPerSecond;
    const bytes = this.recording.bytes;
    while (this.offset < bytes.byteLength && this.offset < due) {
      const end = Math.min(bytes.byteLength, this.offset + this.chunkBytes);
      this.onChunk(bytes.slice(this.offset, end));
      this.offset = end;
    }
    if (this.offset >= bytes.byteLength) {
      this.stop();
      this.onDone();
    }
  }
}

/** Plays a recording `delaySeconds` from now; returns a stop function. */
export function playDelayed(context, audioBuffer, delaySeconds) {
  const source = context.createBufferSource();
  source.buffer = audioBuffer;
  source.connect(context.destination);
  source.start(context.currentTime + delaySeconds);
  return () => {
    try {
      source.stop();
    } catch {
      // never started or already stopped
    }
  };
}
