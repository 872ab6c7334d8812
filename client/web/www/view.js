// The three.js drawing: the avatar's skinned body (body.js) on the server's skeleton, the terrain
// with a metre grid and a finer pattern that shows motion, foot marks where the stance feet were,
// the third-person camera following the heading, and the touch region's top-down ground view
// rendered into the region's square of the same canvas.
import * as THREE from 'three';
import { Body } from './body.js';

/** Layers: the region's top-down camera sees the ground and the foot discs, not the body. */
const LAYER_BODY = 1;
const LAYER_REGION = 2;
const UP = new THREE.Vector3(0, 1, 0);
/** The lowest resolution (device pixels per CSS pixel) the frame-rate keeper goes to. */
const MIN_PIXEL_RATIO = 0.35;
/** Where the third-person camera sits relative to the avatar (m). */
const CAMERA_BEHIND_M = 3.4;
const CAMERA_HEIGHT_M = 1.9;
/**
 * How quickly the camera swings round after the heading (time constant, s): the model's heading
 * itself is smooth, so a short lag only takes the jitter out; mid-turn the camera stays within a
 * few degrees of straight behind, so the region's ground view and the fingers agree with it.
 */
const CAMERA_HEADING_TAU_SECS = 0.06;
/** Foot marks kept on the ground (the oldest goes first). */
const FOOT_MARKS = 40;

/**
 * The ground's material: a metre grid drawn in the fragment shader from the world position (no
 * texture: software renderers pay dearly for texture filtering), antialiased by screen-space
 * derivatives, with flat shading so slopes and steps read clearly.
 */
function groundMaterial() {
  const material = new THREE.MeshStandardMaterial({ color: '#7d8a76', roughness: 0.95, flatShading: true });
  material.onBeforeCompile = (shader) => {
    shader.vertexShader = shader.vertexShader
      .replace('#include <common>', '#include <common>\nvarying vec3 vGroundPos;')
      .replace('#include <project_vertex>', '#include <project_vertex>\nvGroundPos = (modelMatrix * vec4(transformed, 1.0)).xyz;');
    shader.fragmentShader = shader.fragmentShader
      .replace('#include <common>', '#include <common>\nvarying vec3 vGroundPos;')
      .replace('#include <color_fragment>', `#include <color_fragment>
        vec2 toLine = abs(fract(vGroundPos.xz - 0.5) - 0.5) / max(fwidth(vGroundPos.xz), vec2(1e-4));
        float line = 1.0 - min(min(toLine.x, toLine.y) / 1.5, 1.0);
        // A 25 cm checker of slightly different greens, and a hash speckle per 5 cm cell, so the
        // ground visibly streams past under a walking avatar.
        vec2 cell = floor(vGroundPos.xz * 4.0);
        float checker = mod(cell.x + cell.y, 2.0);
        vec2 fine = floor(vGroundPos.xz * 20.0);
        float speckle = fract(sin(dot(fine, vec2(12.9898, 78.233))) * 43758.5453);
        diffuseColor.rgb *= 0.93 + 0.07 * checker + 0.08 * (speckle - 0.5);
        diffuseColor.rgb = mix(diffuseColor.rgb, vec3(0.28, 0.32, 0.27), line * 0.85);`);
  };
  return material;
}

export class View {
  constructor(canvas, regionGroundSideM) {
    this.canvas = canvas;
    // High-density screens need no multisampling; it would only cost fill rate.
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: devicePixelRatio < 2 });
    this.maxPixelRatio = Math.min(devicePixelRatio, 2);
    this.renderer.setPixelRatio(this.maxPixelRatio);
    this.renderer.shadowMap.enabled = true;
    // The shadow map is drawn once per frame, for the 3D view, not again for the region's view.
    this.renderer.shadowMap.autoUpdate = false;
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color('#9fc3dd');
    this.scene.fog = new THREE.Fog('#9fc3dd', 25, 60);

    const hemisphere = new THREE.HemisphereLight('#ffffff', '#55604f', 1.6);
    hemisphere.layers.enableAll();
    this.scene.add(hemisphere);
    this.sun = new THREE.DirectionalLight('#ffffff', 2.2);
    this.sun.position.set(4, 8, 3);
    this.sun.castShadow = true;
    this.sun.shadow.mapSize.set(1024, 1024);
    Object.assign(this.sun.shadow.camera, { left: -4, right: 4, top: 4, bottom: -4, near: 0.5, far: 20 });
    this.sun.layers.enableAll();
    this.scene.add(this.sun, this.sun.target);

    this.camera = new THREE.PerspectiveCamera(55, 1, 0.05, 120);
    this.camera.layers.enable(LAYER_BODY);
    const half = regionGroundSideM / 2;
    this.regionCamera = new THREE.OrthographicCamera(-half, half, half, -half, 0.1, 50);
    this.regionCamera.layers.set(0);
    this.regionCamera.layers.enable(LAYER_REGION);

    this.body = null;
    this.cameraHeading = null;
    this.cameraMs = null;
    // Foot marks: a dark print where each stance foot came down, the newest FOOT_MARKS kept.
    this.marks = new THREE.InstancedMesh(
      new THREE.CircleGeometry(1, 20).rotateX(-Math.PI / 2),
      new THREE.MeshBasicMaterial({ color: '#262b22', transparent: true, opacity: 0.55, depthWrite: false, polygonOffset: true, polygonOffsetFactor: -2, polygonOffsetUnits: -2 }),
      FOOT_MARKS,
    );
    this.marks.count = 0;
    this.marks.frustumCulled = false;
    this.marks.renderOrder = 1;
    this.marks.layers.enableAll();
    this.scene.add(this.marks);
    this.nextMark = 0;
    this.wasDown = [false, false];
    this.groundAt = () => 0;
    this.footDiscs = [0, 1].map((foot) => {
      const disc = new THREE.Mesh(
        new THREE.CircleGeometry(0.07, 24),
        new THREE.MeshBasicMaterial({ color: foot === 0 ? '#1e88e5' : '#fb8c00', transparent: true, opacity: 0.9 }),
      );
      disc.rotation.x = -Math.PI / 2;
      disc.layers.set(LAYER_REGION);
      this.scene.add(disc);
      return disc;
    });
  }

  /** Builds the terrain mesh on the grid `xs` x `zs` (m) with `heights` row by row along x. */
  setTerrain(xs, zs, heights) {
    const nx = xs.length;
    const nz = zs.length;
    const geometry = new THREE.BufferGeometry();
    const positions = new Float32Array(nx * nz * 3);
    for (let j = 0; j < nz; j++) {
      for (let i = 0; i < nx; i++) {
        const k = j * nx + i;
        positions.set([xs[i], heights[k], zs[j]], k * 3);
      }
    }
    const indices = [];
    for (let j = 0; j + 1 < nz; j++) {
      for (let i = 0; i + 1 < nx; i++) {
        const a = j * nx + i;
        indices.push(a, a + nx, a + 1, a + 1, a + nx, a + nx + 1);
      }
    }
    geometry.setAttribute('position', new THREE.BufferAttribute(positions, 3));
    geometry.setIndex(indices);
    geometry.computeVertexNormals();
    const ground = new THREE.Mesh(geometry, groundMaterial());
    ground.receiveShadow = true;
    // A new terrain (a study scene's) replaces the one drawn before.
    if (this.ground) {
      this.scene.remove(this.ground);
      this.ground.geometry.dispose();
    }
    this.ground = ground;
    this.scene.add(ground);
  }

  /** The terrain's height at world (x, z), for placing foot marks. */
  setGroundHeight(groundAt) {
    this.groundAt = groundAt;
  }

  /** The body from the server's skeleton (body.js): one skinned mesh. */
  setSkeleton(names, parents, offsets) {
    if (this.body) {
      this.scene.remove(this.body.mesh);
      this.body.mesh.geometry.dispose();
      this.body.mesh.material.dispose();
    }
    this.body = new Body(names, parents, offsets);
    this.body.mesh.layers.set(LAYER_BODY);
    this.scene.add(this.body.mesh);
    this.feet = ['Foot_L', 'Foot_R'].map((n) => names.indexOf(n));
    this.toes = ['Toes_L', 'Toes_R'].map((n) => names.indexOf(n));
  }

  /** Forgets the foot marks (a new session). */
  clearFootMarks() {
    this.marks.count = 0;
    this.nextMark = 0;
    this.wasDown = [false, false];
  }

  /**
   * Poses the body from world joint positions (3 floats per joint) and rotations (4 per joint),
   * shows the contact feet in the region view, leaves a foot mark where a foot lands, and moves
   * the cameras to the avatar frame `[x, y, z, heading]`.
   */
  update(positions, rotations, avatar, contacts) {
    if (!this.body) return;
    this.body.update(positions, rotations);
    const [x, y, z, heading] = avatar;
    this.feet?.forEach((joint, foot) => {
      const disc = this.footDiscs[foot];
      const down = joint >= 0 && Boolean(contacts[foot]);
      disc.visible = down;
      if (down) disc.position.set(positions[joint * 3], positions[joint * 3 + 1] - 0.05, positions[joint * 3 + 2]);
      if (down && !this.wasDown[foot]) this.addFootMark(positions, joint, this.toes[foot]);
      this.wasDown[foot] = down;
    });
    this.followCamera(x, y, z, heading);
    const forward = new THREE.Vector3(Math.sin(heading), 0, Math.cos(heading));
    this.regionCamera.position.set(x, y + 20, z);
    this.regionCamera.up.copy(forward);
    this.regionCamera.lookAt(x, y, z);
    this.sun.position.set(x + 4, y + 8, z + 3);
    this.sun.target.position.set(x, y, z);
  }

  /** A footprint between the ankle and the toes, along the foot, on the ground. */
  addFootMark(positions, ankle, toe) {
    const a = new THREE.Vector3().fromArray(positions, ankle * 3);
    const t = toe >= 0 ? new THREE.Vector3().fromArray(positions, toe * 3) : a.clone();
    const centre = a.clone().lerp(t, 0.6);
    const yaw = Math.atan2(t.x - a.x, t.z - a.z);
    centre.y = this.groundAt(centre.x, centre.z) + 0.004;
    const m = new THREE.Matrix4().compose(
      centre,
      new THREE.Quaternion().setFromAxisAngle(UP, yaw),
      new THREE.Vector3(0.055, 1, 0.12),
    );
    this.marks.setMatrixAt(this.nextMark, m);
    this.marks.instanceMatrix.needsUpdate = true;
    this.nextMark = (this.nextMark + 1) % FOOT_MARKS;
    this.marks.count = Math.min(FOOT_MARKS, this.marks.count + 1);
  }

  /**
   * Third person: straight behind and above the avatar, the heading followed with a short,
   * frame-rate independent lag ([`CAMERA_HEADING_TAU_SECS`]).
   */
  followCamera(x, y, z, heading) {
    const now = performance.now();
    const dt = this.cameraMs === null ? 0 : Math.min(0.5, (now - this.cameraMs) / 1000);
    this.cameraMs = now;
    if (this.cameraHeading === null) this.cameraHeading = heading;
    let d = heading - this.cameraHeading;
    d = Math.atan2(Math.sin(d), Math.cos(d));
    this.cameraHeading += d * (1 - Math.exp(-dt / CAMERA_HEADING_TAU_SECS));
    const h = this.cameraHeading;
    this.camera.position.set(x - Math.sin(h) * CAMERA_BEHIND_M, y + CAMERA_HEIGHT_M, z - Math.cos(h) * CAMERA_BEHIND_M);
    this.camera.lookAt(x + Math.sin(h) * 1.2, y + 0.9, z + Math.cos(h) * 1.2);
  }

  /** How far the camera's heading trails the avatar's (rad), for the test hook. */
  cameraLagRad(heading) {
    if (this.cameraHeading === null) return 0;
    const d = heading - this.cameraHeading;
    return Math.atan2(Math.sin(d), Math.cos(d));
  }

  /**
   * Keeps the frame rate up on weak GPUs (and software rendering): below 45 fps the resolution
   * drops toward what would give 55 fps if drawing cost went with the pixel count; above 58 it
   * creeps back up.
   */
  adaptResolution(fps) {
    const ratio = this.renderer.getPixelRatio();
    let next = ratio;
    if (fps < 45) next = Math.max(MIN_PIXEL_RATIO, ratio * Math.max(0.5, Math.sqrt(fps / 55)));
    else if (fps > 58) next = Math.min(this.maxPixelRatio, ratio * 1.1);
    if (Math.abs(next - ratio) > 0.01) this.renderer.setPixelRatio(next);
  }

  /** Draws the 3D view, then the top-down view into `regionRect` (a DOMRect of the region; `null`
   * when no region is shown). */
  render(regionRect) {
    const width = this.canvas.clientWidth;
    const height = this.canvas.clientHeight;
    const size = this.renderer.getSize(new THREE.Vector2());
    if (size.x !== width || size.y !== height) {
      this.renderer.setSize(width, height, false);
      this.camera.aspect = width / height;
      this.camera.updateProjectionMatrix();
    }
    this.renderer.setScissorTest(false);
    this.renderer.setViewport(0, 0, width, height);
    this.renderer.shadowMap.needsUpdate = true;
    this.renderer.render(this.scene, this.camera);
    if (!regionRect) return;
    const side = regionRect.width;
    const bottom = height - regionRect.bottom;
    this.renderer.setScissorTest(true);
    this.renderer.setScissor(regionRect.left, bottom, side, side);
    this.renderer.setViewport(regionRect.left, bottom, side, side);
    this.renderer.render(this.scene, this.regionCamera);
    this.renderer.setScissorTest(false);
  }
}
