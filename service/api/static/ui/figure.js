// Stick figures of the 15 canonical joints on a canvas, and the one animation clock that moves
// them all, so every figure on the page shows the same instant of its own clip.
//
// Projection: orthographic, from a fixed camera 35 degrees around the vertical axis and 12
// degrees above the ground. The camera follows the root over the ground (the figure stays in
// the middle, the ground grid slides under it), and the scale fits the whole clip in the canvas.

const AZIMUTH = (35 * Math.PI) / 180;
const ELEVATION = (12 * Math.PI) / 180;
const COS_A = Math.cos(AZIMUTH);
const SIN_A = Math.sin(AZIMUTH);
const COS_E = Math.cos(ELEVATION);
const SIN_E = Math.sin(ELEVATION);
const GRID_STEP_M = 0.5;
const GRID_RADIUS_M = 1.5;
const MARGIN_PX = 8;
const HEAD_RADIUS_M = 0.1;

const COLORS = {
  left: "#2f6fde",
  right: "#e0702a",
  centre: "#3b4252",
  grid: "120, 130, 150",
  shadow: "rgba(40, 50, 70, 0.16)",
};

function sideOf(name) {
  if (/^l(sho|elb|wri|hip|knee|ank)$/.test(name)) return "left";
  if (/^r(sho|elb|wri|hip|knee|ank)$/.test(name)) return "right";
  return "centre";
}

/**
 * Project a world point (metres, Y-up) relative to the ground point under the root.
 * @returns {[number, number, number]} screen x (right), screen y (up), depth (towards camera).
 */
function project(dx, dy, dz) {
  const x1 = dx * COS_A + dz * SIN_A;
  const z1 = -dx * SIN_A + dz * COS_A;
  return [x1, dy * COS_E - z1 * SIN_E, z1 * COS_E + dy * SIN_E];
}

/** An animated stick figure of one clip's canonical skeleton, drawn on a canvas. */
export class StickFigure {
  /**
   * @param {HTMLCanvasElement} canvas Its CSS size (width/height attributes) is the drawing size.
   * @param {{fps: number, joints: string[], parents: number[], frames: number[][][]}} motion
   *   The answer of GET /v1/clips/{id}/skeleton: frames (n_frames, 15, 3) in metres, Y-up.
   */
  constructor(canvas, motion) {
    this.canvas = canvas;
    this.fps = motion.fps;
    this.parents = motion.parents;
    this.frames = motion.frames;
    this.nFrames = motion.frames.length;
    this.sides = motion.joints.map(sideOf);
    this.head = motion.joints.indexOf("head");
    this.neck = motion.joints.indexOf("neck");
    this.lastFrame = -1;
    canvas.dataset.fps = String(this.fps);
    canvas.dataset.frames = String(this.nFrames);
    this.context = canvas.getContext("2d");
    this._size();
    this._fit();
  }

  /** Duration of the clip in seconds. */
  get duration() {
    return this.nFrames / this.fps;
  }

  _size() {
    const ratio = window.devicePixelRatio || 1;
    this.width = Number(this.canvas.getAttribute("width")) || this.canvas.clientWidth || 160;
    this.height = Number(this.canvas.getAttribute("height")) || this.canvas.clientHeight || 200;
    this.canvas.style.width = `${this.width}px`;
    this.canvas.style.height = `${this.height}px`;
    this.canvas.width = Math.round(this.width * ratio);
    this.canvas.height = Math.round(this.height * ratio);
    this.context.setTransform(ratio, 0, 0, ratio, 0, 0);
  }

  /** The floor is the lowest joint of the clip; the scale fits every frame in the canvas. */
  _fit() {
    let floor = Infinity;
    for (const frame of this.frames) for (const p of frame) floor = Math.min(floor, p[1]);
    this.floor = Number.isFinite(floor) ? floor : 0;
    let maxAbsX = 0.3;
    let minY = 0;
    let maxY = 0.5;
    for (const frame of this.frames) {
      const root = frame[0];
      for (const p of frame) {
        const [x, y] = project(p[0] - root[0], p[1] - this.floor, p[2] - root[2]);
        maxAbsX = Math.max(maxAbsX, Math.abs(x));
        minY = Math.min(minY, y);
        maxY = Math.max(maxY, y);
      }
    }
    // Room for the head's circle above the top joint, and for the ground grid's front edge.
    maxY += HEAD_RADIUS_M;
    maxAbsX += HEAD_RADIUS_M / 2;
    minY = Math.min(minY, -0.35);
    const usableW = this.width - 2 * MARGIN_PX;
    const usableH = this.height - 2 * MARGIN_PX;
    this.scale = Math.min(usableW / (2 * maxAbsX), usableH / (maxY - minY));
    this.originX = this.width / 2;
    this.originY = this.height - MARGIN_PX + minY * this.scale;
  }

  /** Frame index shown at time `t` seconds (clips loop over their own length). */
  frameAt(t) {
    if (this.nFrames === 0) return -1;
    const index = Math.floor(t * this.fps) % this.nFrames;
    return index < 0 ? index + this.nFrames : index;
  }

  /** Draw the frame of time `t`; does nothing when that frame is already on the canvas. */
  draw(t) {
    const index = this.frameAt(t);
    if (index === this.lastFrame || index < 0) return;
    this.lastFrame = index;
    this.canvas.dataset.frame = String(index);
    const ctx = this.context;
    const frame = this.frames[index];
    const root = frame[0];
    ctx.clearRect(0, 0, this.width, this.height);
    this._drawGround(ctx, root);
    const points = frame.map((p) => project(p[0] - root[0], p[1] - this.floor, p[2] - root[2]));
    const toScreen = ([x, y]) => [this.originX + x * this.scale, this.originY - y * this.scale];
    const screen = points.map(toScreen);

    const bones = [];
    for (let j = 0; j < this.parents.length; j += 1) {
      const parent = this.parents[j];
      if (parent >= 0) bones.push([parent, j, (points[parent][2] + points[j][2]) / 2]);
    }
    bones.sort((a, b) => a[2] - b[2]); // far bones first
    const lineWidth = Math.max(1.5, this.scale * 0.035);
    ctx.lineCap = "round";
    ctx.lineJoin = "round";
    for (const [parent, child] of bones) {
      ctx.strokeStyle = COLORS[this.sides[child]];
      ctx.lineWidth = lineWidth;
      ctx.beginPath();
      ctx.moveTo(...screen[parent]);
      ctx.lineTo(...screen[child]);
      ctx.stroke();
    }
    ctx.fillStyle = COLORS.centre;
    for (let j = 0; j < screen.length; j += 1) {
      ctx.beginPath();
      ctx.arc(screen[j][0], screen[j][1], lineWidth * 0.7, 0, 2 * Math.PI);
      ctx.fill();
    }
    if (this.head >= 0 && this.neck >= 0) {
      const [hx, hy] = screen[this.head];
      const [nx, ny] = screen[this.neck];
      const radius = Math.max(3, Math.min(Math.hypot(hx - nx, hy - ny) * 0.55, HEAD_RADIUS_M * this.scale));
      ctx.lineWidth = lineWidth * 0.8;
      ctx.strokeStyle = COLORS.centre;
      ctx.fillStyle = "#ffffff";
      ctx.beginPath();
      ctx.arc(hx, hy, radius, 0, 2 * Math.PI);
      ctx.fill();
      ctx.stroke();
    }
  }

  /** A grid on the floor around the root, fading with distance, and the root's shadow. */
  _drawGround(ctx, root) {
    const toScreen = (wx, wz) => {
      const [x, y] = project(wx - root[0], 0, wz - root[2]);
      return [this.originX + x * this.scale, this.originY - y * this.scale];
    };
    const [sx, sy] = toScreen(root[0], root[2]);
    ctx.fillStyle = COLORS.shadow;
    ctx.beginPath();
    ctx.ellipse(sx, sy, 0.28 * this.scale, 0.28 * this.scale * SIN_E, 0, 0, 2 * Math.PI);
    ctx.fill();

    ctx.lineWidth = 1;
    const segment = GRID_STEP_M / 2;
    const first = (c) => Math.ceil((c - GRID_RADIUS_M) / GRID_STEP_M) * GRID_STEP_M;
    for (const axis of [0, 1]) {
      const across = axis === 0 ? root[0] : root[2];
      const along = axis === 0 ? root[2] : root[0];
      for (let c = first(across); c <= across + GRID_RADIUS_M; c += GRID_STEP_M) {
        const start = Math.floor((along - GRID_RADIUS_M) / segment) * segment;
        for (let s = start; s < along + GRID_RADIUS_M; s += segment) {
          const mid = s + segment / 2;
          const distance = Math.hypot(c - across, mid - along);
          const alpha = 0.45 * (1 - distance / GRID_RADIUS_M);
          if (alpha <= 0) continue;
          const a = axis === 0 ? toScreen(c, s) : toScreen(s, c);
          const b = axis === 0 ? toScreen(c, s + segment) : toScreen(s + segment, c);
          ctx.strokeStyle = `rgba(${COLORS.grid}, ${alpha.toFixed(3)})`;
          ctx.beginPath();
          ctx.moveTo(...a);
          ctx.lineTo(...b);
          ctx.stroke();
        }
      }
    }
  }
}

/**
 * The page's single animation clock: one requestAnimationFrame loop advances a shared time and
 * draws every registered figure at it. Figures whose canvas left the page are dropped.
 */
export class Clock {
  constructor() {
    this.time = 0;
    this.speed = 1;
    this.playing = !window.matchMedia?.("(prefers-reduced-motion: reduce)").matches;
    this.figures = new Set();
    this.listeners = new Set();
    this._last = null;
    this._handle = 0;
  }

  /** Register a figure and draw it at once. */
  add(figure) {
    this.figures.add(figure);
    figure.draw(this.time);
    this._schedule();
  }

  /** Call `listener(time)` on every tick; returns a function that unsubscribes. */
  onTick(listener) {
    this.listeners.add(listener);
    return () => this.listeners.delete(listener);
  }

  /** Start every figure again from its first frame. */
  restart() {
    this.seek(0);
  }

  /** Show time `t` seconds on every figure. */
  seek(t) {
    this.time = Math.max(0, t);
    for (const figure of this.figures) {
      figure.lastFrame = -1;
      figure.draw(this.time);
    }
    for (const listener of this.listeners) listener(this.time);
  }

  play() {
    this.playing = true;
    this._schedule();
  }

  pause() {
    this.playing = false;
  }

  _schedule() {
    if (!this._handle && this.figures.size) {
      this._last = null;
      this._handle = requestAnimationFrame((now) => this._tick(now));
    }
  }

  _tick(now) {
    this._handle = 0;
    if (this._last !== null && this.playing) {
      this.time += ((now - this._last) / 1000) * this.speed;
    }
    this._last = now;
    for (const figure of this.figures) {
      if (figure.canvas.isConnected) figure.draw(this.time);
      else this.figures.delete(figure);
    }
    for (const listener of this.listeners) listener(this.time);
    if (this.figures.size) {
      this._handle = requestAnimationFrame((t) => this._tick(t));
    }
  }
}

/** The one clock of the page. */
export const clock = new Clock();

const cache = new Map();
const CACHE_SIZE = 96;

/**
 * Fetch a clip's skeleton once per page (the answers are kept in a small LRU map).
 * @param {string} clipId
 * @param {(id: string) => Promise<object>} load The API call.
 */
export function loadSkeleton(clipId, load) {
  if (cache.has(clipId)) {
    const hit = cache.get(clipId);
    cache.delete(clipId);
    cache.set(clipId, hit);
    return hit;
  }
  const promise = load(clipId).catch((err) => {
    cache.delete(clipId);
    throw err;
  });
  cache.set(clipId, promise);
  while (cache.size > CACHE_SIZE) cache.delete(cache.keys().next().value);
  return promise;
}
