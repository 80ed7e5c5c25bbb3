// The two small instruments of the page: a level meter of the audio being
// sent, and a strip chart of speech loudness against the figure's hand speed
// over the last seconds, both drawn on 2-D canvases.

const FLOOR_DB = -70;

export class LevelMeter {
  constructor(element) {
    this.element = element;
  }

  show(db) {
    const share = Math.max(0, Math.min(1, (db - FLOOR_DB) / -FLOOR_DB));
    this.element.style.setProperty('--level', share.toFixed(3));
    this.element.setAttribute('aria-valuenow', Math.round(Math.max(FLOOR_DB, db)));
  }
}

/** Loudness (dB) and hand speed (cm/s) per frame, plotted against frame time. */
export class StripChart {
  constructor(canvas, seconds = 10, fps = 30) {
    this.canvas = canvas;
    this.frames = seconds * fps;
    this.fps = fps;
    this.loudness = new Map();
    this.speed = new Map();
  }

  clear() {
    this.loudness.clear();
    this.speed.clear();
  }

  addLoudness(frame, db) {
    this.loudness.set(frame, db);
  }

  addSpeed(frame, cmPerSecond) {
    this.speed.set(frame, cmPerSecond);
  }

  draw(nowFrame) {
    const { canvas } = this;
    const width = (canvas.width = canvas.clientWidth * devicePixelRatio);
    const height = (canvas.height = canvas.clientHeight * devicePixelRatio);
    const g = canvas.getContext('2d');
    g.clearRect(0, 0, width, height);
    const first = Math.floor(nowFrame) - this.frames;
    const x = (frame) => ((frame - first) / this.frames) * width;
    const line = (series, colour, toUnit) => {
      g.strokeStyle = colour;
      g.lineWidth = 1.5 * devicePixelRatio;
      g.beginPath();
      let drawing = false;
      for (let frame = first; frame <= nowFrame; frame++) {
        const value = series.get(frame);
        if (value === undefined) {
          drawing = false;
          continue;
        }
        const y = height - Math.max(0, Math.min(1, toUnit(value))) * (height - 4) - 2;
        if (drawing) g.lineTo(x(frame), y);
        else g.moveTo(x(frame), y);
        drawing = true;
      }
      g.stroke();
    };
    line(this.loudness, '#2b6cb0', (db) => (db - FLOOR_DB) / -FLOOR_DB);
    line(this.speed, '#c05621', (speed) => speed / 150);
    for (const frame of [...this.loudness.keys()]) if (frame < first - this.fps) this.loudness.delete(frame);
    for (const frame of [...this.speed.keys()]) if (frame < first - this.fps) this.speed.delete(frame);
  }
}
