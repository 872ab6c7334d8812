// The WebSocket link and its states, told truthfully to the participant: connecting, connected,
// reconnecting (dropped; the session is resumed with its resume token), stopped (the server said
// bye because it is shutting down: wait for it to come back and start a new session) and ended
// (a refusal only a person can fix, such as a wrong study token; the settings stay reachable).
// Every loss is retried with growing delays; after a resume the page says so, and when the server
// no longer has the session (restarted, or past its resume grace) it says that a new session began.

/** Reconnect delays (ms), growing to the last one while the server stays away. */
export const RECONNECT_DELAYS_MS = [250, 500, 1000, 2000, 3000];
/** A connection that has taken input but sent nothing back for this long is treated as dropped. */
const SILENCE_LIMIT_MS = 3000;
/** How long a resumed / new-session notice stays up (ms). */
const NOTICE_MS = 6000;
/** Refusals that retrying later can cure (the server may have room then). */
const RETRYABLE_REFUSALS = new Set(['server_full', 'idle_timeout']);

/**
 * `options`: `url()` (throws on a bad address), `client()` (the current WebClient),
 * `renewClient()` (replaces it with a fresh one: a new session), `onHello(message)`, `onPose(message)`,
 * `onChange(link)` (state or notice changed), `tokenHint` (what a refused token's banner advises).
 */
export class Link {
  constructor(options) {
    this.options = options;
    this.socket = null;
    this.state = 'connecting'; // connecting | connected | reconnecting | stopped | ended
    this.message = '';
    this.notice = ''; // '' | resumed | new_session
    this.noticeText = '';
    this.attempts = 0;
    this.unansweredSinceMs = null;
    this.timer = 0;
    this.noticeTimer = 0;
    this.sessionId = '';
    this.latencyMs = null;
    this.resumes = 0;
    this.newSessions = 0;
    /** Why the last session was lost, for the new-session notice. */
    this.lostBecause = '';
    this.retryAtMs = null;
  }

  get connected() {
    return this.state === 'connected' && this.socket?.readyState === WebSocket.OPEN;
  }

  set(state, message = '') {
    this.state = state;
    this.message = message;
    this.options.onChange(this);
  }

  setNotice(kind, text) {
    clearTimeout(this.noticeTimer);
    this.notice = kind;
    this.noticeText = text;
    if (kind) this.noticeTimer = setTimeout(() => this.setNotice('', ''), NOTICE_MS);
    this.options.onChange(this);
  }

  connect() {
    clearTimeout(this.timer);
    this.retryAtMs = null;
    let url;
    try {
      url = this.options.url();
    } catch {
      this.set('ended', 'The server address in the settings is not a valid address; fix it there.');
      return;
    }
    this.url = url;
    const socket = new WebSocket(url, ['touchwalker.msgpack']);
    socket.binaryType = 'arraybuffer';
    this.socket = socket;
    socket.onopen = () => {
      this.unansweredSinceMs = null;
      socket.send(this.options.client().hello_frame());
    };
    socket.onmessage = (event) => {
      if (socket !== this.socket) return;
      this.unansweredSinceMs = null;
      const data = typeof event.data === 'string' ? new TextEncoder().encode(event.data) : new Uint8Array(event.data);
      const client = this.options.client();
      const message = JSON.parse(client.receive(data, performance.now()));
      if (message.kind === 'clock_probe') {
        // Echoed at once: the server measures the round trip (docs/protocol.md, clock probes).
        const reply = client.take_clock_reply();
        if (reply) socket.send(reply);
        return;
      }
      this.handle(message);
    };
    socket.onclose = (event) => {
      if (socket !== this.socket) return;
      this.socket = null;
      this.closed(event);
    };
  }

  /** The socket is gone: decide what the participant sees and when to try again. */
  closed(event) {
    const client = this.options.client();
    client.disconnected();
    client.cancel_touches();
    if (this.state === 'ended') return; // a refusal already said why; the settings restart it
    if (client.phase() === 'ended') {
      if (this.state === 'stopped') {
        // The server's bye came first: the session is gone there; the next one is new.
        this.options.renewClient();
      } else {
        this.set('ended', `The server closed the session (${event.code} ${event.reason || 'no reason given'}).`);
        return;
      }
    }
    if (this.state === 'connected') {
      this.lostBecause ||= 'the connection dropped';
      this.set('reconnecting', 'Connection lost — reconnecting…');
    } else if (this.state !== 'stopped' && this.state !== 'reconnecting') {
      this.set('connecting', `Cannot reach the server — retrying…`);
    }
    // 4011: the server drained and saved the session for another; resume there at once.
    if (event.code === 4011) this.lostBecause = 'the server moved the session to another';
    // 4004: the resume token was unknown; the fresh hello may go at once.
    const atOnce = event.code === 4011 || (event.code === 4004 && this.options.client().phase() === 'disconnected');
    this.retry(atOnce ? 0 : null);
  }

  /** Tries again after the next backoff delay (or `delayMs`). */
  retry(delayMs = null) {
    const delay = delayMs ?? RECONNECT_DELAYS_MS[Math.min(this.attempts, RECONNECT_DELAYS_MS.length - 1)];
    this.attempts += 1;
    this.retryAtMs = performance.now() + delay;
    this.timer = setTimeout(() => this.connect(), delay);
    this.options.onChange(this);
  }

  handle(message) {
    switch (message.kind) {
      case 'hello': {
        this.attempts = 0;
        const hadSession = Boolean(this.sessionId);
        if (message.resumed) {
          this.resumes += 1;
          this.setNotice('resumed', 'Reconnected — the walk goes on where it stopped.');
        } else if (hadSession) {
          this.newSessions += 1;
          const why = this.lostBecause ? ` (${this.lostBecause})` : '';
          this.setNotice('new_session', `New session: the server no longer had the last one${why}. The walk starts afresh.`);
        }
        this.lostBecause = '';
        this.sessionId = message.session_id;
        this.options.onHello(message);
        this.set('connected');
        break;
      }
      case 'pose':
        if (message.latency_ms !== null) {
          this.latencyMs = this.latencyMs === null ? message.latency_ms : 0.9 * this.latencyMs + 0.1 * message.latency_ms;
        }
        this.options.onPose?.(message);
        break;
      case 'event':
        if (message.code === 'unknown_resume_token') {
          this.lostBecause = 'the server restarted or waited too long';
        } else if (message.fatal && RETRYABLE_REFUSALS.has(message.code)) {
          // Retry later with a fresh session.
          this.options.renewClient();
          this.set('connecting', `${message.message} — retrying…`);
        } else if (message.fatal) {
          const tokenHint = message.message.includes('new link') ? '' : ` ${this.options.tokenHint ?? 'Check the study token in the settings.'}`;
          const hint = message.code === 'bad_token' ? tokenHint : ' Check the settings.';
          this.set('ended', `${message.message}.${hint}`);
        } else {
          console.warn(`server event ${message.code}: ${message.message}`);
        }
        break;
      case 'bye':
        this.lostBecause = 'the server was stopped';
        this.set('stopped', `The server is stopping (${message.reason}). This page reconnects when it is back.`);
        break;
      case 'error':
        console.error(message.message);
        break;
    }
  }

  /** Sends an input frame (if there is one); closes a connection that stopped answering. */
  send(frame, now) {
    const socket = this.socket;
    if (!socket || socket.readyState !== WebSocket.OPEN) return;
    if (frame) {
      socket.send(frame);
      this.unansweredSinceMs ??= now;
    }
    if (this.unansweredSinceMs !== null && now - this.unansweredSinceMs > SILENCE_LIMIT_MS) socket.close(4000, 'no answer');
  }

  /** Ends the session (settings changed) and starts a new one at once. */
  restart(byeFrame) {
    const old = this.socket;
    this.socket = null;
    clearTimeout(this.timer);
    if (old && old.readyState === WebSocket.OPEN) {
      old.send(byeFrame);
      old.close(1000, 'settings changed');
    }
    this.sessionId = '';
    this.attempts = 0;
    this.latencyMs = null;
    this.lostBecause = '';
    this.setNotice('', '');
    this.set('connecting');
    this.connect();
  }

  /** A person asked to try now (the banner's button). */
  retryNow() {
    if (this.socket) return;
    if (this.options.client().phase() === 'ended') this.options.renewClient();
    this.attempts = 0;
    this.set('connecting', 'Connecting…');
    this.connect();
  }
}
