// The study settings: the condition (TouchWalker or the virtual-joystick baseline), handedness,
// touch-region size, the screen's physical scale (bank-card calibration), server address, study
// token, participant and session labels, and the experimenter's HUD figures. Stored in localStorage; query parameters (?condition=, ?token=,
// ?participant=, ?session=, ?server=, ?hand=, ?scale=, ?experimenter=) override them, so a lab can hand out
// tablets with a prepared link.

const STORAGE_KEY = 'touchwalker.settings';
/** The paper's touch region: 4.25 cm per side (6 cm is its diagonal), offered from x0.5 to x1.5. */
export const REGION_SIDE_CM = 4.25;
export const SCALE_MIN = 0.5;
export const SCALE_MAX = 1.5;
/** A bank card (ISO/IEC 7810 ID-1) is 85.60 mm by 53.98 mm. */
export const CARD_WIDTH_CM = 8.56;
const CARD_ASPECT = 53.98 / 85.6;
/**
 * CSS pixels per physical centimetre before calibration: the CSS reference (96 px per inch), the
 * same on every browser. Browsers do not expose a display's density and user agents lie, so the
 * size is only right after the bank-card calibration; until then it is the same on every browser
 * of a device rather than a guess from the user agent.
 */
export const UNCALIBRATED_CSS_PX_PER_CM = 96 / 2.54;

/** The study conditions a session may run in (docs/protocol.md, "The joystick condition"). */
export const CONDITIONS = ['touchwalker', 'joystick'];

const DEFAULTS = {
  condition: 'touchwalker',
  hand: 'right',
  scale: 1,
  server: '',
  token: '',
  participant: '',
  session: '',
  // The experimenter's figures (frame rate, latency, tick) in the HUD.
  experimenter: false,
  // Physical calibration in *device* pixels per cm (CSS px x devicePixelRatio), so it survives
  // page zoom; 0 = not calibrated, use the estimate.
  devicePxPerCm: 0,
};

/** Settings loaded from storage, then the page's query parameters. */
export function loadSettings() {
  let stored = {};
  try {
    stored = JSON.parse(localStorage.getItem(STORAGE_KEY) || '{}');
  } catch {
    stored = {};
  }
  const settings = { ...DEFAULTS, ...stored };
  const query = new URLSearchParams(location.search);
  for (const key of ['token', 'participant', 'session', 'server', 'hand', 'condition']) {
    if (query.has(key)) settings[key] = query.get(key);
  }
  if (query.has('scale')) settings.scale = Number(query.get('scale'));
  if (query.has('experimenter')) settings.experimenter = query.get('experimenter') !== '0';
  settings.hand = settings.hand === 'left' ? 'left' : 'right';
  settings.condition = CONDITIONS.includes(settings.condition) ? settings.condition : 'touchwalker';
  settings.scale = clampScale(settings.scale);
  settings.experimenter = settings.experimenter === true;
  saveSettings(settings);
  return settings;
}

export function saveSettings(settings) {
  try {
    localStorage.setItem(STORAGE_KEY, JSON.stringify(settings));
  } catch {
    // Private browsing may refuse storage; the settings still hold for this page.
  }
}

function clampScale(scale) {
  return Number.isFinite(scale) ? Math.min(SCALE_MAX, Math.max(SCALE_MIN, scale)) : 1;
}

/** CSS pixels per physical centimetre: the calibration if there is one, else the CSS reference. */
export function cssPxPerCm(settings) {
  return settings.devicePxPerCm > 0 ? settings.devicePxPerCm / devicePixelRatio : UNCALIBRATED_CSS_PX_PER_CM;
}

/** The touch region's side in CSS pixels as the settings ask (the layout may have to shrink it). */
export function regionSidePx(settings) {
  return REGION_SIDE_CM * settings.scale * cssPxPerCm(settings);
}

/** The WebSocket URL: the server-address setting, else this page's own server. */
export function socketUrl(settings) {
  const secure = location.protocol === 'https:';
  const server = settings.server.trim();
  if (!server) return `${secure ? 'wss' : 'ws'}://${location.host}/ws`;
  let url = server;
  if (/^https?:\/\//i.test(url)) url = url.replace(/^http/i, 'ws');
  else if (!/^wss?:\/\//i.test(url)) url = `${secure ? 'wss' : 'ws'}://${url}`;
  const parsed = new URL(url);
  if (parsed.pathname === '/' || parsed.pathname === '') parsed.pathname = '/ws';
  return parsed.toString();
}

/**
 * The settings form and the calibration dialog. `onLayout` runs when only the layout changed
 * (hand, size, calibration); `onSession` when the connection or labels did (a new session).
 */
export function bindSettingsPanel(settings, { onLayout, onSession, onShowGuide }) {
  const form = document.getElementById('settings');
  const fields = form.elements;
  const show = () => {
    fields.condition.value = settings.condition;
    fields.hand.value = settings.hand;
    fields.scale.value = String(settings.scale);
    fields['scale-out'].value = `×${settings.scale.toFixed(1)}`;
    fields.server.value = settings.server;
    fields.token.value = settings.token;
    fields.participant.value = settings.participant;
    fields.session.value = settings.session;
    fields.experimenter.checked = settings.experimenter;
    document.getElementById('calibration-state').textContent = settings.devicePxPerCm > 0
      ? `Calibrated on this device: ${cssPxPerCm(settings).toFixed(1)} CSS px per cm.`
      : 'Not calibrated: sizes assume 96 CSS px per inch, which few tablets have. Calibrate before a study.';
    form.hidden = false;
  };
  document.getElementById('open-settings').addEventListener('click', show);
  document.getElementById('close-settings').addEventListener('click', () => { form.hidden = true; });
  document.getElementById('show-guide').addEventListener('click', () => {
    form.hidden = true;
    onShowGuide();
  });
  fields.scale.addEventListener('input', () => {
    fields['scale-out'].value = `×${Number(fields.scale.value).toFixed(1)}`;
  });
  form.addEventListener('submit', (event) => {
    event.preventDefault();
    const before = {
      server: settings.server, token: settings.token, participant: settings.participant, session: settings.session,
      condition: settings.condition,
    };
    settings.condition = CONDITIONS.includes(fields.condition.value) ? fields.condition.value : 'touchwalker';
    settings.hand = fields.hand.value === 'left' ? 'left' : 'right';
    settings.scale = clampScale(Number(fields.scale.value));
    settings.server = fields.server.value.trim();
    settings.token = fields.token.value;
    settings.participant = fields.participant.value.trim();
    settings.session = fields.session.value.trim();
    settings.experimenter = fields.experimenter.checked;
    saveSettings(settings);
    form.hidden = true;
    onLayout();
    if (Object.keys(before).some((k) => before[k] !== settings[k])) onSession();
  });

  const dialog = document.getElementById('calibration');
  const card = document.getElementById('card');
  const slider = document.getElementById('card-width');
  const drawCard = () => {
    const width = Number(slider.value);
    card.style.width = `${width}px`;
    card.style.height = `${width * CARD_ASPECT}px`;
  };
  // The calibration replaces the settings panel on screen (never over it) and returns to it.
  const openCalibration = () => {
    form.hidden = true;
    slider.value = String(Math.round(CARD_WIDTH_CM * cssPxPerCm(settings)));
    drawCard();
    dialog.hidden = false;
  };
  const closeCalibration = () => {
    dialog.hidden = true;
    show();
  };
  document.getElementById('calibrate').addEventListener('click', openCalibration);
  slider.addEventListener('input', drawCard);
  document.getElementById('calibration-done').addEventListener('click', () => {
    settings.devicePxPerCm = (Number(slider.value) / CARD_WIDTH_CM) * devicePixelRatio;
    saveSettings(settings);
    onLayout();
    closeCalibration();
  });
  document.getElementById('calibration-cancel').addEventListener('click', closeCalibration);
  document.getElementById('calibration-reset').addEventListener('click', () => {
    settings.devicePxPerCm = 0;
    saveSettings(settings);
    slider.value = String(Math.round(CARD_WIDTH_CM * cssPxPerCm(settings)));
    drawCard();
    onLayout();
  });
}
