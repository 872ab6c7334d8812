// The participant's side of a study (docs/study.md): joining by the link the dashboard shows
// (`/?study=ID&token=T`; the token leaves the address bar at once and is kept for this tab
// only), then the study's steps in order from the server (/study/api/me): consent, forms one
// item per screen with large targets, each condition's tutorial and tasks in the page's task UI
// (the session opened in that step's condition, under the participant's label and token), the
// interview and the thank-you screen. Every answer is sent the moment it is given; the server
// records it. The experimenter can start, pause and advance from the dashboard; the page follows.
// The stage reached in a tutorial or task is sent too (and kept for this tab), so a reload or a
// restarted server continues at that stage. A link the server refuses (void, unknown, or this
// address locked out for a minute) stops the polling and says what to do.

const TOKEN_KEY = 'touchwalker.study';
const STAGE_KEY = 'touchwalker.study.stage';
const POLL_MS = 1500;

function element(tag, className, text) {
  const el = document.createElement(tag);
  if (className) el.className = className;
  if (text !== undefined) el.textContent = text;
  return el;
}

function button(label, action, className = '') {
  const b = element('button', className, label);
  b.type = 'button';
  b.addEventListener('click', action);
  return b;
}

/** Marks the answer given earlier among a question's buttons. */
function chosen(b, isChosen) {
  if (isChosen) b.classList.add('chosen');
  b.setAttribute('aria-pressed', String(isChosen));
  return b;
}

/**
 * What was wrong with a refused answer, in a participant's words: the item's range from the
 * study file for numbers, the server's reason (without its field name) otherwise.
 */
export function plainRefusal(item, value, serverMessage) {
  const has = (v) => v !== undefined && v !== null;
  if (item.type === 'integer' || item.type === 'number') {
    const kind = item.type === 'integer' ? 'a whole number' : 'a number';
    let range = '';
    if (has(item.min) && has(item.max)) range = ` from ${item.min} to ${item.max}`;
    else if (has(item.min)) range = ` of ${item.min} or more`;
    else if (has(item.max)) range = ` of ${item.max} or less`;
    const entered = String(value ?? '').trim();
    if (entered && /outside/.test(serverMessage)) return `${entered} is outside the range here: please enter ${kind}${range}.`;
    return `Please enter ${kind}${range}.`;
  }
  const reason = serverMessage.replace(/^`[^`]*`:\s*/, '').replaceAll('`', '"');
  return `That answer was not taken: ${reason}.`.replace(/\.\.$/, '.');
}

export class Study {
  /**
   * The study this page joined, or null without `?study=` in the address. Runs before the
   * settings are read, so the token never reaches the stored settings.
   */
  static async join() {
    const query = new URLSearchParams(location.search);
    const id = query.get('study');
    if (!id) return null;
    let saved = {};
    try { saved = JSON.parse(sessionStorage.getItem(TOKEN_KEY) || '{}'); } catch { saved = {}; }
    const token = query.get('token') || (saved.id === id ? saved.token : '');
    try { sessionStorage.setItem(TOKEN_KEY, JSON.stringify({ id, token })); } catch { /* private mode */ }
    // The token leaves the address bar (and the history) at once.
    history.replaceState(null, '', `${location.pathname}?study=${encodeURIComponent(id)}`);
    const study = new Study(id, token);
    await study.refresh();
    // The page's session is this step's: a motion step's page is loaded for it alone.
    study.loadedFor = study.motionStep() ? study.step().index : null;
    return study;
  }

  constructor(id, token) {
    this.id = id;
    this.token = token;
    this.info = null;
    this.me = null;
    this.error = '';
    this.linkError = '';
    /** The server refused the link (401 unknown, 410 void, 429 locked out): { status, message }. */
    this.refused = null;
    this.itemIndex = 0;
    /** Answers given on this page (form/condition/item -> value), shown again on Back. */
    this.given = new Map();
    /** A refused entry, kept in its field: `{key, value}`. */
    this.draft = null;
    this.shownKey = '';
    this.inMotionStep = false;
    const css = element('link');
    css.rel = 'stylesheet';
    css.href = 'study.css';
    document.head.append(css);
    this.root = element('div', 'study-screen');
    this.root.id = 'study';
    document.body.append(this.root);
  }

  async api(path, body) {
    const response = await fetch(`study/api/${path}`, {
      method: body === undefined ? 'GET' : 'POST',
      headers: { Authorization: `Bearer ${this.token}`, ...(body === undefined ? {} : { 'Content-Type': 'application/json' }) },
      body: body === undefined ? undefined : JSON.stringify(body),
      cache: 'no-store',
    });
    const text = await response.text();
    if (!response.ok) {
      const error = new Error(text.trim() || `${response.status}`);
      error.status = response.status;
      error.retryAfterS = Number(response.headers.get('Retry-After')) || 60;
      throw error;
    }
    return JSON.parse(text);
  }

  async refresh() {
    if (!this.token) {
      this.refuse({ status: 401, message: 'This link is incomplete: it has no token. Open the whole link again (or scan the QR code), or ask the experimenter for a new link.' });
      return;
    }
    try {
      const state = await this.api('me');
      this.info = state.study;
      this.me = state.me;
      this.linkError = '';
    } catch (e) {
      if ([401, 410, 429].includes(e.status)) {
        this.refuse(e);
      } else {
        // The server gone for a moment (restarting) or failing: the page keeps asking.
        this.linkError = e.status ? e.message : 'The study server cannot be reached just now; this page keeps trying.';
      }
    }
  }

  /**
   * The server refused the link: no more polling with it (each try would count toward this
   * address's failed attempts). A lockout (429) is tried once more after its wait.
   */
  refuse({ status, message, retryAfterS = 60 }) {
    this.refused = { status, message };
    clearInterval(this.timer);
    this.timer = 0;
    this.polling = false;
    if (status === 429) {
      clearTimeout(this.retryTimer);
      this.retryTimer = setTimeout(() => {
        this.refused = null;
        this.shownKey = '';
        this.startPolling();
        this.poll();
      }, retryAfterS * 1000);
    }
  }

  startPolling() {
    if (this.refused || this.polling) return;
    this.polling = true;
    this.timer = setInterval(() => this.poll(), POLL_MS);
  }

  /** The current step, or null. */
  step() {
    return this.me && this.me.current < this.me.steps.length ? this.me.steps[this.me.current] : null;
  }

  /** Whether the current step moves the avatar (a tutorial or task in a condition). */
  motionStep() {
    const step = this.step();
    return Boolean(step && (step.kind === 'tutorial' || step.kind === 'task'));
  }

  /** The session settings this step asks for (condition, participant label, token, session label). */
  applyTo(settings) {
    const step = this.step();
    settings.token = this.token;
    if (this.me) settings.participant = this.me.participant;
    if (step?.condition) settings.condition = step.condition;
    if (step) settings.session = `${this.id}/step${step.index}-${step.reference ?? step.kind}`;
    if (this.me?.region_scale) settings.scale = this.me.region_scale;
  }

  /** Starts showing the steps; `hooks`: `tasks` (the Tasks UI). */
  start(hooks) {
    this.hooks = hooks;
    this.render();
    this.startPolling();
  }

  async poll() {
    const before = this.me ? `${this.me.current}/${this.me.status}` : '';
    await this.refresh();
    const after = this.me ? `${this.me.current}/${this.me.status}` : '';
    if (before !== after || this.linkError || this.refused) this.onChange();
  }

  /**
   * Progress moved (here or on the dashboard). Entering or leaving a tutorial or task loads the
   * page afresh, so its session opens in that step's condition (and closes after it).
   */
  onChange() {
    const wanted = this.motionStep() ? this.step().index : null;
    if (this.me && !this.refused && wanted !== this.loadedFor) {
      this.hooks?.leaving?.();
      location.reload();
      return;
    }
    this.render();
  }

  async finishStep() {
    const step = this.step();
    if (!step) return;
    try {
      this.me = await this.api('me/step', { done: step.index });
      this.error = '';
    } catch (e) {
      this.error = e.message;
    }
    this.itemIndex = 0;
    this.onChange();
  }

  /** The task UI finished the step's task. */
  taskDone() {
    this.finishStep();
  }

  /**
   * The task UI shows stage `stage` (0 = the first) of this step's task: kept for this tab and
   * sent to the server, so a reload (this tab) or a restarted server (any tab) continues there.
   */
  stageReached(stage) {
    const step = this.step();
    if (!step || !this.motionStep()) return;
    try {
      sessionStorage.setItem(STAGE_KEY, JSON.stringify({ id: this.id, participant: this.me.participant, step: step.index, stage }));
    } catch { /* private mode */ }
    this.api('me/stage', { step: step.index, stage }).catch((e) => console.warn(`the stage reached was not recorded: ${e.message}`));
  }

  /** The stage to continue at in motion step `step` (after a reload or a restart), or null. */
  resumeStage(step) {
    let saved = null;
    try { saved = JSON.parse(sessionStorage.getItem(STAGE_KEY) || 'null'); } catch { saved = null; }
    const local = saved && saved.id === this.id && saved.participant === this.me.participant && saved.step === step.index ? saved.stage : -1;
    const stage = Math.max(this.me.stage ?? -1, local);
    return stage >= 0 ? stage : null;
  }

  /** The participant chose a region size in the TouchWalker tutorial. */
  regionChosen(scale) {
    this.api('me/region', { scale }).catch((e) => { this.error = e.message; this.render(); });
  }

  screen(title, text, buttons = []) {
    const box = element('div', 'study-box');
    if (title) box.append(element('h2', '', title));
    // Paragraphs only at blank lines: a study file's wrapped lines join into one paragraph.
    if (text) for (const paragraph of String(text).split(/\n\s*\n/)) box.append(element('p', '', paragraph.replace(/\s*\n\s*/g, ' ').trim()));
    if (buttons.length) {
      const row = element('div', 'study-buttons');
      row.append(...buttons);
      box.append(row);
    }
    this.root.replaceChildren(box);
    this.root.hidden = false;
  }

  render() {
    if (this.refused) {
      this.shownKey = '';
      this.renderRefused();
      return;
    }
    if (this.linkError && !this.me) {
      this.screen('Connecting to the study…', this.linkError);
      this.root.dataset.screen = 'error';
      return;
    }
    const me = this.me;
    const step = this.step();
    // The study paused: a running task's clock stops with it (and runs again on resume).
    this.hooks?.tasks?.setPaused(Boolean(this.inMotionStep && me.status === 'paused'));
    const key = `${me.current}/${me.status}/${this.itemIndex}/${this.error}/${this.linkError}`;
    if (key === this.shownKey) return;
    this.shownKey = key;
    if (this.inMotionStep && me.current === this.motionIndex && me.status === 'running') {
      this.root.hidden = true;
      return;
    }
    this.root.dataset.step = String(me.current);
    const problem = this.error || this.linkError;
    const notice = problem ? `\n\n${problem}` : '';
    if (me.status === 'waiting') {
      this.root.dataset.screen = 'waiting';
      this.screen(this.info.title, `Welcome, ${me.participant}. The experimenter will start your session in a moment.${notice}`);
      return;
    }
    if (me.status === 'paused') {
      this.root.dataset.screen = 'paused';
      this.screen('Paused', 'The experimenter has paused the session. Please wait.');
      return;
    }
    if (me.status === 'done' || !step) {
      this.root.dataset.screen = 'done';
      this.screen('Thank you', this.info.thanks || 'That is all. Thank you for taking part.');
      return;
    }
    this.root.dataset.screen = step.kind;
    switch (step.kind) {
      case 'consent':
        this.screen('Consent', `${this.info.consent || 'Do you agree to take part in this study?'}${notice}`, [
          button('I agree', () => this.finishStep(), 'primary big'),
          button('I do not agree', () => this.screen('Thank you', 'Please tell the experimenter; nothing more is recorded.'), 'big'),
        ]);
        break;
      case 'form':
        this.renderItem(step, notice);
        break;
      case 'tutorial':
      case 'task':
        this.renderMotionStep(step, notice);
        break;
      case 'interview':
        this.screen('Interview', this.info.interview || 'The experimenter will now interview you.');
        break;
      case 'thanks':
        this.screen('Thank you', this.info.thanks || 'That is all. Thank you for taking part.', [
          button('Finish', () => this.finishStep(), 'primary big'),
        ]);
        break;
      default:
        this.screen('', `Unknown step ${step.kind}: please ask the experimenter.`);
    }
  }

  /** A refused link: what happened and what to do; nothing else on the page is reachable. */
  renderRefused() {
    const { status, message } = this.refused;
    const said = message.charAt(0).toUpperCase() + message.slice(1);
    if (status === 429) {
      this.screen('Please wait a moment', `${said}.\n\nThis page tries again by itself. If it keeps happening, ask the experimenter.`);
    } else if (status === 410) {
      // The server says why in brackets: the study ended, or a newer link was given.
      const why = /\(([^)]+)\)/.exec(message)?.[1];
      this.screen('Please ask the experimenter for a new link', why ? `This link no longer works: ${why}.` : said);
    } else if (this.token) {
      this.screen('Please ask the experimenter for a new link',
        'This server does not know this link. Open the whole link again (or scan its QR code); if that does not help, the experimenter can give you a new one.');
    } else {
      this.screen('Please ask the experimenter for a new link', said);
    }
    this.root.dataset.screen = status === 429 ? 'locked' : 'refused';
    this.root.dataset.refused = String(status);
  }

  renderMotionStep(step, notice) {
    // Back after a reload or a restart: straight on at the stage reached.
    const resumeAt = this.inMotionStep ? null : this.resumeStage(step);
    if (resumeAt !== null) {
      this.beginMotion(step, resumeAt);
      return;
    }
    const condition = step.condition === 'joystick' ? 'the virtual joystick' : 'finger walking (TouchWalker)';
    const text = `${step.instruction || ''}\n\nThis part uses ${condition}.${notice}`;
    this.screen(step.kind === 'tutorial' ? 'Tutorial' : 'Task', text, [
      button('Begin', () => this.beginMotion(step, null), 'primary big'),
    ]);
  }

  /** Hands the screen to the task UI: the step's task from its start, or from stage `fromStage`. */
  async beginMotion(step, fromStage) {
    this.root.hidden = true;
    this.inMotionStep = true;
    this.motionIndex = step.index;
    await this.hooks.tasks.ready;
    this.hooks.tasks.begin(step.reference, fromStage);
  }

  renderItem(step, notice) {
    const form = this.info.forms.find((f) => f.id === step.reference);
    if (!form) {
      this.screen('', `The form ${step.reference} is missing from the study: please ask the experimenter.`);
      return;
    }
    const items = form.items;
    if (this.itemIndex >= items.length) {
      this.finishStep();
      return;
    }
    const item = items[this.itemIndex];
    const box = element('div', 'study-box study-item');
    box.dataset.item = item.id;
    box.append(element('div', 'study-progress', `${form.title} · ${this.itemIndex + 1} of ${items.length}`));
    box.append(element('h2', 'study-question', item.text));
    const key = `${form.id}/${step.condition ?? ''}/${item.id}`;
    const answer = async (value) => {
      try {
        await this.api('me/answers', { form: form.id, answers: { [item.id]: value } });
        this.error = '';
        this.given.set(key, value);
        this.draft = null;
        this.itemIndex += 1;
      } catch (e) {
        // The entry stays, with what is wrong in plain words.
        this.error = plainRefusal(item, value, e.message);
        this.draft = { key, value };
      }
      this.render();
    };
    const earlier = this.draft?.key === key ? this.draft.value : this.given.get(key);
    const row = element('div', 'study-answers');
    if (item.type === 'likert') {
      const min = item.min ?? 1;
      const max = item.max ?? 7;
      row.classList.add('likert');
      for (let v = min; v <= max; v++) row.append(chosen(button(String(v), () => answer(v), 'big point'), earlier === v));
      box.append(row);
      if (item.anchors) {
        const anchors = element('div', 'study-anchors');
        anchors.append(element('span', '', item.anchors[0]), element('span', '', item.anchors[1]));
        box.append(anchors);
      }
    } else if (item.type === 'choice') {
      for (const option of item.options) row.append(chosen(button(option, () => answer(option), 'big'), earlier === option));
      box.append(row);
    } else {
      const input = element(item.type === 'text' ? 'textarea' : 'input', 'study-input');
      if (item.type !== 'text') {
        input.type = 'number';
        input.inputMode = item.type === 'integer' ? 'numeric' : 'decimal';
        input.step = item.type === 'integer' ? '1' : 'any';
        if (item.min !== undefined && item.min !== null) input.min = String(item.min);
        if (item.max !== undefined && item.max !== null) input.max = String(item.max);
      }
      if (earlier !== undefined) input.value = String(earlier);
      row.append(input, button('Next', () => answer(input.value), 'primary big'));
      box.append(row);
      setTimeout(() => input.focus(), 0);
    }
    if (this.error) box.append(element('p', 'study-error', this.error));
    else if (notice) box.append(element('p', 'study-error', notice.trim()));
    if (this.itemIndex > 0) {
      box.append(button('Back', () => { this.itemIndex -= 1; this.error = ''; this.draft = null; this.render(); }, 'study-back'));
    }
    this.root.replaceChildren(box);
    this.root.hidden = false;
  }

  /** For the test hook. */
  state() {
    return {
      participant: this.me?.participant ?? null,
      status: this.me?.status ?? null,
      current: this.me?.current ?? null,
      step: this.step(),
      screen: this.root.hidden ? null : this.root.dataset.screen,
      refused: this.refused?.status ?? null,
      polling: this.polling,
      stage: this.me?.stage ?? null,
      item: this.root.querySelector('.study-item')?.dataset.item ?? null,
      error: this.error,
      text: this.root.hidden ? '' : this.root.textContent,
    };
  }
}
