// The first-run guide: an animated pair of fingertips walking in the touch region and a thumb
// rocking on the facing stick (in the joystick condition: a thumb pushing the movement stick), with
// one instruction line, until the participant has taken a few steps. The experimenter can show it
// again from the settings.

/** Finger landings in the region (or movement-stick pushes) that count as "has walked". */
const LANDINGS_TO_DISMISS = 4;
/** Or this far walked (m). */
const DISTANCE_TO_DISMISS_M = 0.6;

export class Guide {
  /** `onHide` runs when the guide goes, so the instruction line changes with it. */
  constructor({ region, joystick, moveStick, onHide = () => {} }) {
    this.onHide = onHide;
    this.elements = [];
    const finger = (parent, cls) => {
      const el = document.createElement('div');
      el.className = `guide-dot ${cls}`;
      el.setAttribute('aria-hidden', 'true');
      parent.appendChild(el);
      this.elements.push(el);
      return el;
    };
    finger(region, 'guide-finger guide-left');
    finger(region, 'guide-finger guide-right');
    finger(joystick, 'guide-thumb');
    finger(moveStick, 'guide-push');
    this.shown = false;
    this.landings = 0;
    this.start = null;
    this.dismissedAt = null;
  }

  /** Shows the guide (page load, a new participant, or the settings' "show the guide"). */
  show() {
    this.shown = true;
    this.landings = 0;
    this.start = null;
    document.body.classList.add('guide-on');
  }

  hide() {
    if (!this.shown) return;
    this.shown = false;
    this.dismissedAt = performance.now();
    document.body.classList.remove('guide-on');
    this.onHide();
  }

  /** A finger landed on the region (or a thumb on the movement stick). */
  landed() {
    if (!this.shown) return;
    this.landings += 1;
    if (this.landings >= LANDINGS_TO_DISMISS) this.hide();
  }

  /** The avatar's root position (m), each frame: walking far enough also dismisses it. */
  moved(root) {
    if (!this.shown || !root) return;
    this.start ??= root;
    if (Math.hypot(root[0] - this.start[0], root[2] - this.start[2]) > DISTANCE_TO_DISMISS_M) this.hide();
  }
}
