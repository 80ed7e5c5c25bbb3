// AudioWorklet processor of the microphone source: cuts the input (at the
// AudioContext's rate, which sources.js asks to be the model's) into chunks of
// `chunkFrames` samples, mono, as little-endian 16-bit PCM, and posts each,
// transferred, not copied, to the port the page hands over (the stream
// worker's, so that audio reaches the socket without waiting for the page's
// main thread).

class PcmChunker extends AudioWorkletProcessor {
  constructor(options) {
    super();
    this.chunkFrames = options.processorOptions.chunkFrames;
    this.chunk = new Int16Array(this.chunkFrames);
    this.filled = 0;
    this.out = null;
    this.port.onmessage = (event) => {
      this.out = event.data.port;
    };
  }

  process(inputs) {
    const channels = inputs[0];
    if (!channels || channels.length === 0) return true;
    const frames = channels[0].length;
    for (let i = 0; i < frames; i++) {
      let sum = 0;
      for (const channel of channels) sum += channel[i];
      const sample = Math.max(-1, Math.min(1, sum / channels.length));
      this.chunk[this.filled++] = Math.round(sample * 32767);
      if (this.filled === this.chunkFrames) {
        if (this.out) this.out.postMessage(this.chunk.buffer, [this.chunk.buffer]);
        this.chunk = new Int16Array(this.chunkFrames);
        this.filled = 0;
      }
    }
    return true;
  }
}

registerProcessor('pcm-chunker', PcmChunker);
