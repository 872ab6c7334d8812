// The study tasks in the page: a task picker (from the server's /scenes/tasks.json), the
// tutorial's touch-region size step (TouchWalker: x0.5-x1.5), and each stage in turn — its
// scene loaded into the client core (which runs the stage rules on every pose), drawn by
// scene.js, its title, instruction and timer on screen, a start card and a "done" card. The
// marks and moves the rules ask for are sent on the session's socket. `?task=t1` or `?scene=s3`
// in the page's address skips the picker.
import { SceneView } from './scene.js';

const REGION_SCALES = [0.5, 0.75, 1, 1.25, 1.5];

function element(tag, className, text) {
  const el = document.createElement(tag);
  if (className) el.className = className;
  if (text !== undefined) el.textContent = text;
  return el;
}

export class Tasks {
  /**
   * `hooks`: `client()` the current WebClient, `view` the View, `send(bytes)` on the session's
   * socket (false when closed), `condition()`, `setRegionScale(scale)`; in a study `picker:
   * false` (no task picker), `regionScales()` (the study's sizes), `onTaskDone(id, results)`
   * (instead of the "done" card) and `onStage(index)` (a stage's start card is shown).
   */
  constructor(hooks) {
    this.hooks = hooks;
    this.sceneView = new SceneView(hooks.view.scene);
    this.task = null;
    this.stages = [];
    this.index = -1;
    this.sceneText = null;
    this.sceneFile = null;
    this.error = '';
    this.results = [];
    this.card = element('div', 'task-card');
    this.card.hidden = true;
    this.hud = element('div', 'task-hud');
    this.hud.hidden = true;
    this.hudTitle = element('div', 'task-title');
    this.hudInstruction = element('div', 'task-instruction');
    this.hudTimer = element('div', 'task-timer');
    this.hudNote = element('div', 'task-note');
    this.hudNote.hidden = true;
    this.hud.append(this.hudTitle, this.hudInstruction, this.hudTimer, this.hudNote);
    this.judging = false;
    this.advancing = false;
    this.falls = 0;
    this.showsSpeed = false;
    // The stage's panel sits in the top bar's task slot, under the bar (layout.js keeps the
    // controls below it); the cards in the middle of the screen.
    (document.getElementById('task-slot') ?? document.body).append(this.hud);
    document.body.append(this.card);
    const params = new URLSearchParams(location.search);
    this.ready = this.boot(params.get('task'), params.get('scene'));
  }

  async fetchJson(path) {
    const response = await fetch(path, { cache: 'no-store' });
    const text = await response.text();
    if (!response.ok) throw new Error(`${path}: ${response.status} ${text.trim()}`);
    return text;
  }

  async boot(taskId, sceneName) {
    try {
      this.list = JSON.parse(await this.fetchJson('scenes/tasks.json'));
    } catch (e) {
      this.list = { tasks: [] };
      if (taskId || sceneName) this.fail(`The task list cannot be loaded: ${e.message}`);
      return;
    }
    if (taskId || sceneName) {
      await this.begin(taskId ?? sceneName);
    } else if (this.hooks.picker !== false) {
      this.showPicker();
    }
  }

  fail(message) {
    this.error = message;
    this.judging = false;
    this.showCard(message, [['Back to the tasks', () => this.showPicker()]]);
  }

  showCard(text, buttons) {
    this.card.replaceChildren(element('p', '', text));
    const row = element('div', 'task-buttons');
    for (const [label, action] of buttons) {
      const button = element('button', '', label);
      button.type = 'button';
      button.addEventListener('click', action);
      row.append(button);
    }
    this.card.append(row);
    this.card.hidden = false;
  }

  showPicker() {
    this.showPanel(false);
    const buttons = this.list.tasks.map((t) => [t.title, () => this.begin(t.id)]);
    buttons.push(['Free walk', () => { this.card.hidden = true; }]);
    this.showCard('Choose a task.', buttons);
  }

  /**
   * Starts a task by id, or a single stage by its scene name; from its stage `fromStage` (a
   * study page continuing after a reload or a restart: no region-size choice again).
   */
  async begin(name, fromStage = null) {
    const task = this.list.tasks.find((t) => t.id === name);
    this.task = task ?? { id: name, title: name, stages: [name], region_size_step: false };
    if (!task && !this.list.tasks.some((t) => t.stages.includes(name))) {
      this.fail(`There is no task or stage called "${name}".`);
      return;
    }
    this.stages = this.task.stages;
    this.results = [];
    this.index = fromStage === null ? -1 : Math.min(fromStage, this.stages.length - 1) - 1;
    if (fromStage === null && this.task.region_size_step && this.hooks.condition() === 'touchwalker') {
      const scales = this.hooks.regionScales?.() ?? REGION_SCALES;
      this.showCard('Pick the touch-region size that suits your fingers.', scales.map((s) => [`×${s}`, () => {
        this.hooks.setRegionScale(s);
        this.nextStage();
      }]));
    } else {
      await this.nextStage();
    }
  }

  /**
   * Moves on to the next stage (or the task's end). The stage just ended is no longer judged
   * from here on, and the next one is judged only once its scene is loaded into the client: a
   * second call while one is under way (a double tap on Next) does nothing.
   */
  async nextStage() {
    if (this.advancing) return;
    this.advancing = true;
    try {
      await this.loadStage(this.index + 1);
    } finally {
      this.advancing = false;
    }
  }

  async loadStage(index) {
    this.judging = false;
    this.sceneFile = null;
    this.card.hidden = true;
    this.index = index;
    if (this.index >= this.stages.length) {
      this.showPanel(false);
      if (this.hooks.onTaskDone) {
        // A study's step: the study moves on.
        this.hooks.onTaskDone(this.task.id, this.results);
        return;
      }
      this.showCard(`${this.task.title}: done.`, [['Back to the tasks', () => this.showPicker()]]);
      return;
    }
    const name = this.stages[this.index];
    const file = `scenes/${name}.json`;
    let text;
    try {
      text = await this.fetchJson(file);
    } catch (e) {
      this.fail(`The scene cannot be loaded: ${e.message}`);
      return;
    }
    this.sceneText = text;
    this.sceneFile = file;
    if (!this.loadIntoClient()) return;
    const stage = this.stage();
    this.showPanel(true);
    this.showHud(stage);
    this.judging = true;
    this.showStartCard();
  }

  showStartCard() {
    const stage = this.stage();
    this.showCard(`${stage.title}\n${stage.instruction}`, [['Start', () => this.start()]]);
    this.hooks.onStage?.(this.index);
  }

  /** Loads the current scene into the current client (again after a new session). */
  loadIntoClient() {
    const client = this.hooks.client();
    const error = client.load_scene(this.sceneFile, this.sceneText);
    if (error) {
      this.fail(error);
      return false;
    }
    const view = this.hooks.view;
    view.setTerrain(client.terrain_xs(), client.terrain_zs(), client.terrain_heights());
    const scene = JSON.parse(client.scene_json());
    this.sceneView.setScene(scene);
    this.showsSpeed = (scene.wind ?? []).some((w) => w.min_speed_m_per_s > 0) || (scene.speed_limits ?? []).length > 0;
    this.falls = 0;
    document.getElementById('joystick').hidden = client.stage_facing_fixed();
    this.loaded = client;
    return true;
  }

  /**
   * A new session began (the server restarted, or no longer had the last one): a stage that was
   * being played starts again from its start card, in the new session.
   */
  sessionRenewed() {
    if (!this.sceneFile || !this.card.hidden || this.results.length > this.index) return;
    if (!this.loadIntoClient()) return;
    const stage = this.stage();
    this.showCard(`${stage.title}\n${stage.instruction}`, [['Start', () => this.start()]]);
  }

  /** Starts the loaded stage (the start card's button; tests call it too). */
  start() {
    const client = this.hooks.client();
    if (this.loaded !== client && this.sceneText) this.loadIntoClient();
    if (!client.stage_start(performance.now())) return false;
    this.card.hidden = true;
    return true;
  }

  stage() {
    return this.sceneFile ? JSON.parse(this.hooks.client().stage_json()) : null;
  }

  /** Every display frame: send what the rules asked for, follow the stage on screen. */
  frame() {
    const client = this.hooks.client();
    if (!this.sceneFile || !this.sceneText) return;
    if (this.loaded !== client) {
      // A new session (the old one could not be resumed): the stage starts again from its card.
      if (!this.loadIntoClient()) return;
      if (this.judging) this.showStartCard();
    }
    for (let frame = client.stage_next_frame(); frame; frame = client.stage_next_frame()) this.hooks.send(frame);
    const stage = this.stage();
    if (!stage) return;
    this.sceneView.update(stage, client.has_pose() ? client.avatar_frame() : null, this.hooks.view.camera);
    this.showHud(stage);
    if (!this.judging) return;
    const limit = stage.time_limit_s;
    if (stage.phase === 'running' && !stage.paused && limit > 0 && stage.view.elapsed_s > limit) {
      // The time limit ends the stage: its end mark goes out, and the next frame shows the card.
      client.stage_stop(performance.now(), 'time_limit');
      return;
    }
    if (stage.phase === 'running' && stage.metrics.falls > this.falls) {
      this.falls = stage.metrics.falls;
      this.note('You fell — back to the start. Try again.');
    }
    if (stage.phase === 'complete') {
      // Judged once: the stage's end is recorded and its card shown, whatever ended it.
      this.judging = false;
      this.results.push(stage.metrics);
      const last = this.index + 1 >= this.stages.length;
      const m = stage.metrics;
      const text = m.completion_time_s === null || m.completion_time_s === undefined
        ? `${stage.title}: the time is up (${limit.toFixed(0)} s).`
        : `${stage.title}: done in ${m.completion_time_s.toFixed(1)} s.`;
      this.showCard(text, [[last ? 'Finish' : 'Next stage', () => this.nextStage()]]);
    }
  }

  /** The stage's title, instruction and clock (with its counts and, in speed zones, the speed). */
  showHud(stage) {
    this.hudTitle.textContent = stage.title;
    this.hudInstruction.textContent = stage.instruction;
    const elapsed = stage.view.elapsed_s;
    const limit = stage.time_limit_s;
    const m = stage.metrics;
    const counts = [
      this.showsSpeed && stage.phase === 'running' ? `speed ${stage.view.speed_m_per_s.toFixed(1)} m/s` : '',
      m.falls ? `falls ${m.falls}` : '', m.water_contacts ? `water ${m.water_contacts}` : '',
      stage.view.buttons.length ? `buttons ${m.button_presses}/${stage.view.buttons.length}` : '',
      m.collisions ? `hits ${m.collisions}` : '', stage.view.violating ? 'speed!' : '',
      stage.paused ? 'paused' : '',
    ].filter(Boolean).join(' · ');
    const clock = limit > 0 ? `${Math.max(0, limit - elapsed).toFixed(0)} s left` : `${elapsed.toFixed(1)} s`;
    const timer = `${clock}${counts ? ` · ${counts}` : ''}`;
    if (this.hudTimer.textContent !== timer) this.hudTimer.textContent = timer;
    this.hudTimer.classList.toggle('late', limit > 0 && elapsed > limit);
  }

  /** Shows or hides the stage's panel; the layout then keeps the controls below it. */
  showPanel(shown) {
    if (this.hud.hidden === !shown) return;
    this.hud.hidden = !shown;
    this.hooks.relayout?.();
  }

  /** A short note under the stage's clock for a few seconds (a fall). */
  note(text) {
    this.hudNote.textContent = text;
    this.hudNote.hidden = false;
    clearTimeout(this.noteTimer);
    this.noteTimer = setTimeout(() => { this.hudNote.hidden = true; }, 3000);
  }

  /** The study paused (`true`) or resumed: the running stage's clock stops and runs again. */
  setPaused(paused) {
    const client = this.hooks.client();
    if (this.sceneFile && this.loaded === client) client.stage_pause(paused, performance.now());
  }

  /** Whether the loaded stage holds the facing (no turning: the facing stick is hidden). */
  facingFixed() {
    return Boolean(this.sceneFile && this.loaded && this.hooks.client().stage_facing_fixed());
  }

  /**
   * The scripted participant of the browser tests: plans the loaded stage (the bots' planner in
   * the client core); `fingers()` then says where its fingers are now. Returns "" or the reason.
   */
  beginBot() {
    return this.hooks.client().bot_begin(performance.now());
  }

  fingers() {
    return JSON.parse(this.hooks.client().bot_fingers(performance.now()));
  }

  /**
   * Loads a scene from its text (a lab trying a new file; the tests' own scenes) as a one-stage
   * task; returns "" or the error naming the file, the field and the problem.
   */
  loadSceneText(file, text) {
    this.task = { id: 'custom', title: file, stages: [file], region_size_step: false };
    this.stages = this.task.stages;
    this.index = 0;
    this.results = [];
    this.sceneFile = file;
    this.sceneText = text;
    const error = this.hooks.client().load_scene(file, text);
    if (error) {
      this.sceneFile = null;
      this.error = error;
      return error;
    }
    this.loadIntoClient();
    this.showPanel(true);
    this.judging = true;
    return '';
  }

  /** For the test hook. */
  state() {
    return {
      task: this.task?.id ?? null, index: this.index, stage: this.stage(), error: this.error, results: this.results.length,
      card: this.card.hidden ? null : this.card.textContent, buttons: this.card.hidden ? [] : [...this.card.querySelectorAll('button')].map((b) => b.textContent),
      panel: this.hud.hidden ? null : this.hud.textContent,
    };
  }
}
