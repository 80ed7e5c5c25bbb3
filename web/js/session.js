// One recell.v1 stream from the page (proto/PROTOCOL.md): opens the
// WebSocket, sends `start`, audio and words, decodes `ready`, binary poses and
// the control messages, and turns every way a stream can end into one
// `closed` event with a message a person can read. It knows nothing of the
// page: app.js listens to its events.

const POSE_KIND = 1;
const POSE_HEADER_BYTES = 24;

// What each close code of the protocol means to the person at the page.
const CLOSE_MEANINGS = {
  1000: 'the stream ended',
  1001: 'the server shut down',
  1006: 'the connection was lost',
  1009: 'a message was too large for the server',
  1011: 'the server failed (its log has the details)',
};

export class StreamSession extends EventTarget {
  /**
   * @param {object} options
   * @param {string} options.base  the server's http(s) origin, e.g. http://127.0.0.1:8080
   * @param {string} options.token an API key, or '' for none
   * @param {object} options.start the `start` message's fields (sample_rate, encoding, ...)
   */
  constructor({ base, token, start }) {
    super();
    this.base = base;
    this.token = token;
    this.start = { type: 'start', pose_format: 'binary', rotation: 'euler_zxy_deg', ...start };
    this.ready = null;
    this.socket = null;
    this.error = null; // the protocol's `error` message, when one came
    this.goingAway = false;
    this.ended = false;
    this.closedBy = null;
  }

  streamUrl() {
    const url = new URL('/v1/stream', this.base);
    url.protocol = url.protocol === 'https:' ? 'wss:' : 'ws:';
    if (this.token) url.searchParams.set('token', this.token);
    return url.toString();
  }

  /** Opens the stream; resolves with the `ready` message, rejects with a readable Error. */
  open() {
    return new Promise((resolve, reject) => {
      let opened = false;
      const socket = new WebSocket(this.streamUrl());
      socket.binaryType = 'arraybuffer';
      this.socket = socket;
      socket.addEventListener('open', () => {
        opened = true;
        socket.send(JSON.stringify(this.start));
      });
      socket.addEventListener('message', (event) => {
        if (typeof event.data !== 'string') {
          this.#pose(event.data);
          return;
        }
        const message = JSON.parse(event.data);
        if (message.type === 'ready') {
          this.ready = message;
          resolve(message);
        }
        this.#control(message);
      });
      socket.addEventListener('close', async (event) => {
        const summary = await this.#closing(event, opened);
        this.closedBy = summary;
        if (!this.ready) reject(new Error(summary.message));
        this.dispatchEvent(new CustomEvent('closed', { detail: summary }));
      });
    });
  }

  sendAudio(bytes) {
    if (this.socket?.readyState === WebSocket.OPEN && !this.ended) this.socket.send(bytes);
  }

  sendWords(words) {
    if (words.length && this.socket?.readyState === WebSocket.OPEN) {
      this.socket.send(JSON.stringify({ type: 'words', words }));
    }
  }

  /** No more input: the server sends the remaining poses, `end`, and closes. */
  end() {
    if (this.socket?.readyState === WebSocket.OPEN && !this.ended) {
      this.ended = true;
      this.socket.send(JSON.stringify({ type: 'end' }));
    }
  }

  /** Leaves at once (the server ends the session; nothing more is sent). */
  abort() {
    if (this.socket && this.socket.readyState <= WebSocket.OPEN) this.socket.close(1000, 'stopped');
  }

  #control(message) {
    if (message.type === 'warning') {
      if (message.code === 'going_away') this.goingAway = true;
      this.dispatchEvent(new CustomEvent('warning', { detail: message }));
    } else if (message.type === 'error') {
      this.error = message;
    } else if (message.type === 'end') {
      this.dispatchEvent(new CustomEvent('end', { detail: message }));
    }
  }

  #pose(buffer) {
    const view = new DataView(buffer);
    if (view.getUint32(0, true) !== POSE_KIND) return;
    const count = (buffer.byteLength - POSE_HEADER_BYTES) / 4;
    const rotations = new Float32Array(count);
    for (let i = 0; i < count; i++) rotations[i] = view.getFloat32(POSE_HEADER_BYTES + 4 * i, true);
    const pose = {
      frame: view.getUint32(4, true),
      time: view.getFloat32(8, true),
      root: [view.getFloat32(12, true), view.getFloat32(16, true), view.getFloat32(20, true)],
      rotations,
      arrival: performance.now(),
    };
    this.dispatchEvent(new CustomEvent('pose', { detail: pose }));
  }

  // Why the stream closed, in words: the protocol's error if one came, the
  // shutdown notice, else the close code; a connection that never opened is
  // looked into (unreachable server, refused key or origin).
  async #closing(event, opened) {
    const base = { code: event.code, clean: event.code === 1000 && !this.error };
    if (this.error) {
      return { ...base, kind: 'error', errorCode: this.error.code, message: `${this.error.code}: ${this.error.message}` };
    }
    if (!opened) return { ...base, kind: 'refused', message: await this.#whyRefused() };
    if (event.code === 1001 || this.goingAway) {
      return { ...base, kind: 'going_away', message: 'the server shut down; the poses of the audio it had were sent' };
    }
    const meaning = CLOSE_MEANINGS[event.code] ?? `closed with code ${event.code} ${event.reason}`.trim();
    return { ...base, kind: event.code === 1000 ? 'ended' : 'lost', message: meaning };
  }

  // Browsers hide why an upgrade failed; the server refuses a plain request
  // for the same reason and says why in its JSON body.
  async #whyRefused() {
    const url = new URL('/v1/stream', this.base);
    if (this.token) url.searchParams.set('token', this.token);
    let response;
    try {
      response = await fetch(url, { cache: 'no-store' });
    } catch {
      return `the server at ${this.base} cannot be reached`;
    }
    try {
      const body = await response.json();
      if (body.type === 'error') return `${body.code}: ${body.message}`;
    } catch {
      // not the protocol's refusal: fall through
    }
    return `the server at ${this.base} did not open a stream (HTTP ${response.status})`;
  }
}
