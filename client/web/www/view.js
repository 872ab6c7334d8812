// The three.js drawing: the avatar as shaded capsules on the server's skeleton, the terrain with
// a metre grid, the third-person camera, and the touch region's top-down ground view rendered
// into the region's square of the same canvas.
import * as THREE from 'three';

/** Layers: the region's top-down camera sees the ground and the foot discs, not the body. */
const LAYER_BODY = 1;
const LAYER_REGION = 2;
const UP = new THREE.Vector3(0, 1, 0);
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

  /**
   * The body from the server's skeleton: a shaded capsule per bone (joint to parent) made of an
   * open cylinder and a sphere at each joint, plus a head. Two instanced meshes, so the whole
   * body is two draw calls (software renderers pay per draw call).
   */
  setSkeleton(names, parents, offsets) {
    if (this.body) for (const mesh of this.body) this.scene.remove(mesh);
    const material = new THREE.MeshStandardMaterial({ color: '#d9dde3', roughness: 0.55, metalness: 0.05 });
    this.limbs = [];
    names.forEach((name, joint) => {
      const parent = parents[joint];
      if (parent < 0 || Math.hypot(...offsets[joint]) < 0.02) return;
      this.limbs.push({ joint, parent, radius: boneRadius(name) });
    });
    // A sphere per joint as wide as the bone ending there (the root's as the spine), then the head.
    this.jointRadii = names.map((name, joint) => (parents[joint] < 0 ? boneRadius('Spine') * 0.9 : boneRadius(name)));
    this.head = names.indexOf('Head');
    this.neck = this.head >= 0 ? parents[this.head] : -1;
    const cylinders = new THREE.InstancedMesh(new THREE.CylinderGeometry(1, 1, 1, 14, 1, true), material, this.limbs.length);
    const spheres = new THREE.InstancedMesh(new THREE.SphereGeometry(1, 16, 12), material, names.length + 1);
    spheres.count = names.length + (this.head >= 0 ? 1 : 0);
    this.body = [cylinders, spheres];
    for (const mesh of this.body) {
      mesh.castShadow = true;
      mesh.frustumCulled = false;
      mesh.layers.set(LAYER_BODY);
      this.scene.add(mesh);
    }
    this.feet = ['Foot_L', 'Foot_R'].map((n) => names.indexOf(n));
  }

  /**
   * Places the body from world joint positions (3 floats per joint), shows the contact feet in
   * the region view and moves the cameras to the avatar frame `[x, y, z, heading]`.
   */
  update(positions, avatar, contacts) {
    const [cylinders, spheres] = this.body;
    const a = new THREE.Vector3();
    const b = new THREE.Vector3();
    const q = new THREE.Quaternion();
    const size = new THREE.Vector3();
    const m = new THREE.Matrix4();
    this.limbs.forEach((limb, i) => {
      a.fromArray(positions, limb.joint * 3);
      b.fromArray(positions, limb.parent * 3);
      const length = a.distanceTo(b);
      q.setFromUnitVectors(UP, a.clone().sub(b).divideScalar(length || 1));
      m.compose(a.add(b).multiplyScalar(0.5), q, size.set(limb.radius, length, limb.radius));
      cylinders.setMatrixAt(i, m);
    });
    q.identity();
    this.jointRadii.forEach((r, joint) => {
      m.compose(a.fromArray(positions, joint * 3), q, size.setScalar(r));
      spheres.setMatrixAt(joint, m);
    });
    if (this.head >= 0) {
      // The head sits a little beyond the Head joint, along the neck.
      a.fromArray(positions, this.head * 3);
      b.fromArray(positions, this.neck * 3);
      a.add(a.clone().sub(b).normalize().multiplyScalar(0.1));
      m.compose(a, q, size.setScalar(0.11));
      spheres.setMatrixAt(this.jointRadii.length, m);
    }
    cylinders.instanceMatrix.needsUpdate = true;
    spheres.instanceMatrix.needsUpdate = true;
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
