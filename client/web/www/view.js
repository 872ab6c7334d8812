// The three.js drawing: the avatar as shaded capsules on the server's skeleton, the terrain with
// a metre grid, the third-person camera, and the touch region's top-down ground view rendered
// into the region's square of the same canvas.
import * as THREE from 'three';

/** Layers: the region's top-down camera sees the ground and the foot discs, not the body. */
const LAYER_BODY = 1;
const LAYER_REGION = 2;
/** The lowest resolution (device pixels per CSS pixel) the frame-rate keeper goes to. */
const MIN_PIXEL_RATIO = 0.35;
/** Where the third-person camera sits relative to the avatar (m). */
const CAMERA_BEHIND_M = 3.4;
const CAMERA_HEIGHT_M = 1.9;

/** Capsule radius (m) for the bone ending at a joint, by the joint's name. */
function boneRadius(name) {
  if (/Spine|Chest/.test(name)) return 0.11;
  if (/Neck/.test(name)) return 0.05;
  if (/Head/.test(name)) return 0.055;
  if (/Shoulder/.test(name)) return 0.05;
  if (/UpperArm/.test(name)) return 0.045;
  if (/LowerArm|Hand/.test(name)) return 0.038;
  if (/UpperLeg/.test(name)) return 0.07;
  if (/LowerLeg/.test(name)) return 0.065;
  if (/Foot/.test(name)) return 0.05;
  if (/Toe/.test(name)) return 0.035;
  return 0.05;
}

function gridTexture() {
  const size = 256;
  const canvas = document.createElement('canvas');
  canvas.width = canvas.height = size;
  const g = canvas.getContext('2d');
  g.fillStyle = '#7d8a76';
  g.fillRect(0, 0, size, size);
  g.strokeStyle = '#4c5748';
  g.lineWidth = 6;
  g.strokeRect(0, 0, size, size);
  g.strokeStyle = '#66735f';
  g.lineWidth = 2;
  g.beginPath();
  g.moveTo(size / 2, 0); g.lineTo(size / 2, size);
  g.moveTo(0, size / 2); g.lineTo(size, size / 2);
  g.stroke();
  const texture = new THREE.CanvasTexture(canvas);
  texture.wrapS = texture.wrapT = THREE.RepeatWrapping;
  texture.anisotropy = 4;
  texture.colorSpace = THREE.SRGBColorSpace;
  return texture;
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

    this.bones = [];
    this.cameraHeading = null;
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
    const uvs = new Float32Array(nx * nz * 2);
    for (let j = 0; j < nz; j++) {
      for (let i = 0; i < nx; i++) {
        const k = j * nx + i;
        positions.set([xs[i], heights[k], zs[j]], k * 3);
        uvs.set([xs[i], zs[j]], k * 2);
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
    geometry.setAttribute('uv', new THREE.BufferAttribute(uvs, 2));
    geometry.setIndex(indices);
    geometry.computeVertexNormals();
    const ground = new THREE.Mesh(geometry, new THREE.MeshStandardMaterial({ map: gridTexture(), roughness: 0.95, flatShading: true }));
    ground.receiveShadow = true;
    this.scene.add(ground);
  }

  /** One capsule per bone (joint to its parent) and a head, from the server's skeleton. */
  setSkeleton(names, parents, offsets) {
    for (const bone of this.bones) this.scene.remove(bone.mesh);
    this.bones = [];
    const material = new THREE.MeshStandardMaterial({ color: '#d9dde3', roughness: 0.55, metalness: 0.05 });
    const up = new THREE.Vector3(0, 1, 0);
    names.forEach((name, joint) => {
      const parent = parents[joint];
      if (parent < 0) return;
      const [x, y, z] = offsets[joint];
      const length = Math.hypot(x, y, z);
      if (length < 0.02) return;
      const radius = boneRadius(name);
      const mesh = new THREE.Mesh(new THREE.CapsuleGeometry(radius, Math.max(0.001, length - radius), 6, 12), material);
      mesh.castShadow = true;
      mesh.layers.set(LAYER_BODY);
      this.scene.add(mesh);
      this.bones.push({ joint, parent, mesh, up });
    });
    this.head = names.indexOf('Head');
    if (this.head >= 0) {
      const mesh = new THREE.Mesh(new THREE.SphereGeometry(0.11, 20, 14), material);
      mesh.castShadow = true;
      mesh.layers.set(LAYER_BODY);
      this.scene.add(mesh);
      this.bones.push({ joint: this.head, parent: -1, neck: parents[this.head], mesh });
    }
    this.feet = ['Foot_L', 'Foot_R'].map((n) => names.indexOf(n));
  }

  /**
   * Places the body from world joint positions (3 floats per joint), shows the contact feet in
   * the region view and moves the cameras to the avatar frame `[x, y, z, heading]`.
   */
  update(positions, avatar, contacts) {
    const a = new THREE.Vector3();
    const b = new THREE.Vector3();
    for (const bone of this.bones) {
      a.fromArray(positions, bone.joint * 3);
      if (bone.parent < 0) {
        // The head sphere sits a little beyond the Head joint, along the neck.
        b.fromArray(positions, bone.neck * 3);
        bone.mesh.position.copy(a).add(a.clone().sub(b).normalize().multiplyScalar(0.1));
        continue;
      }
      b.fromArray(positions, bone.parent * 3);
      bone.mesh.position.copy(a).add(b).multiplyScalar(0.5);
      bone.mesh.quaternion.setFromUnitVectors(bone.up, a.sub(b).normalize());
    }
    const [x, y, z, heading] = avatar;
    this.feet?.forEach((joint, foot) => {
      const disc = this.footDiscs[foot];
      disc.visible = joint >= 0 && contacts[foot];
      if (disc.visible) disc.position.set(positions[joint * 3], positions[joint * 3 + 1] - 0.05, positions[joint * 3 + 2]);
    });
    this.followCamera(x, y, z, heading);
    const forward = new THREE.Vector3(Math.sin(heading), 0, Math.cos(heading));
    this.regionCamera.position.set(x, y + 20, z);
    this.regionCamera.up.copy(forward);
    this.regionCamera.lookAt(x, y, z);
    this.sun.position.set(x + 4, y + 8, z + 3);
    this.sun.target.position.set(x, y, z);
  }

  /** Third person: behind and above the avatar, its heading smoothed so turns do not jerk. */
  followCamera(x, y, z, heading) {
    if (this.cameraHeading === null) this.cameraHeading = heading;
    let d = heading - this.cameraHeading;
    d = Math.atan2(Math.sin(d), Math.cos(d));
    this.cameraHeading += d * 0.08;
    const h = this.cameraHeading;
    const target = new THREE.Vector3(x - Math.sin(h) * CAMERA_BEHIND_M, y + CAMERA_HEIGHT_M, z - Math.cos(h) * CAMERA_BEHIND_M);
    if (!this.cameraPlaced) {
      this.camera.position.copy(target);
      this.cameraPlaced = true;
    } else {
      this.camera.position.lerp(target, 0.15);
    }
    this.camera.lookAt(x + Math.sin(h) * 1.2, y + 0.9, z + Math.cos(h) * 1.2);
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

  /** Draws the 3D view, then the top-down view into `regionRect` (a DOMRect of the region). */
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
    const side = regionRect.width;
    const bottom = height - regionRect.bottom;
    this.renderer.setScissorTest(true);
    this.renderer.setScissor(regionRect.left, bottom, side, side);
    this.renderer.setViewport(regionRect.left, bottom, side, side);
    this.renderer.render(this.scene, this.regionCamera);
    this.renderer.setScissorTest(false);
  }
}
