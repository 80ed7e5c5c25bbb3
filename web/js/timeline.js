// The page's own view of latency: when each chunk of audio was sent, which
// chunk made a frame computable (its audio up to the end of frame
// t + latency_frames, as proto/PROTOCOL.md defines it), and so how long after
// that the frame's pose arrived — the added latency the server and the
// network cost, per frame, with percentiles over the last seconds.

export class Timeline {
  constructor(sampleRate, latencyFrames, fps) {
    this.sampleRate = sampleRate;
    this.latencyFrames = latencyFrames;
    this.fps = fps;
    this.chunkEnds = []; // cumulative sample frames sent after each chunk
    this.chunkTimes = []; // performance.now() of each send
    this.samplesSent = 0;
    this.endTime = null;
  }

  sent(frames, time = performance.now()) {
    this.samplesSent += frames;
    this.chunkEnds.push(this.samplesSent);
    this.chunkTimes.push(time);
  }

  ended(time = performance.now()) {
    this.endTime = time;
  }

  get audioSeconds() {
    return this.samplesSent / this.sampleRate;
  }

  /** When the audio that made `frame` computable was sent; the `end` time for the tail. */
  computableAt(frame) {
    const needed = Math.ceil(((frame + 1 + this.latencyFrames) / this.fps) * this.sampleRate - 1e-6);
    let low = 0;
    let high = this.chunkEnds.length;
    while (low < high) {
      const middle = (low + high) >> 1;
      if (this.chunkEnds[middle] >= needed) high = middle;
      else low = middle + 1;
    }
    return low < this.chunkEnds.length ? this.chunkTimes[low] : this.endTime;
  }

  /** Milliseconds from computable to arrived, or null when not known yet. */
  addedLatency(frame, arrival) {
    const at = this.computableAt(frame);
    return at === null || at === undefined ? null : arrival - at;
  }
}

/** Values with their times, kept for the last `seconds`; percentiles over them. */
export class RecentWindow {
  constructor(seconds) {
    this.span = seconds * 1000;
    this.items = [];
  }

  add(value, time = performance.now()) {
    this.items.push({ value, time });
    while (this.items.length && this.items[0].time < time - this.span) this.items.shift();
  }

  percentile(p) {
    if (!this.items.length) return null;
    const sorted = this.items.map((item) => item.value).sort((a, b) => a - b);
    return sorted[Math.min(sorted.length - 1, Math.floor((p / 100) * sorted.length))];
  }
}
