// The avatar's body: a smooth skinned humanoid generated from the skeleton the server announces
// (no downloaded assets). Every bone gets a tapered, capped tube from its joint to the child's,
// skinned to that bone and blended with the neighbouring bones near the joints so knees, elbows
// and the spine bend smoothly; a head, hands and toe caps on the end joints; flat soles at the
// rest pose's ground so planted feet meet the ground. Coloured by part (shirt, trousers, skin,
// shoes) through vertex colours: one draw call.
import * as THREE from 'three';

/** Radial and lengthwise resolution of each tube. */
const AROUND = 14;
const ALONG = 5;
const CAP_RINGS = 3;
/** How far (fraction of a bone) the skin blends into the neighbouring bone at each end. */
const BLEND = 0.3;

const COLOURS = {
  shirt: new THREE.Color('#4f7cac'),
  trousers: new THREE.Color('#3b4252'),
  skin: new THREE.Color('#e0b894'),
  shoes: new THREE.Color('#2b2b2b'),
};

/**
 * The tube for the bone ending at `name` (radius at its start and end, m; cross-section
 * stretch sideways and front-to-back; colour), or null for a bone drawn by nothing.
 */
function tubeFor(name) {
  const side = (spec) => spec;
  if (/^Spine/.test(name)) return side({ r: [0.13, 0.14], squash: [1.3, 0.85], colour: 'shirt' });
  if (/^Chest/.test(name)) return side({ r: [0.14, 0.15], squash: [1.3, 0.85], colour: 'shirt' });
  if (/^Neck/.test(name)) return side({ r: [0.15, 0.1], squash: [1.25, 0.8], colour: 'shirt' });
  if (/^Head/.test(name)) return side({ r: [0.05, 0.05], squash: [1, 1], colour: 'skin' });
  if (/^Shoulder/.test(name)) return side({ r: [0.075, 0.065], squash: [1, 1], colour: 'shirt' });
  if (/^UpperArm/.test(name)) return side({ r: [0.065, 0.055], squash: [1, 1], colour: 'shirt' });
  if (/^LowerArm/.test(name)) return side({ r: [0.05, 0.04], squash: [1, 1], colour: 'shirt' });
  if (/^Hand/.test(name)) return side({ r: [0.04, 0.032], squash: [1, 1], colour: 'skin' });
  if (/^UpperLeg/.test(name)) return side({ r: [0.12, 0.09], squash: [1, 1], colour: 'trousers' });
  if (/^LowerLeg/.test(name)) return side({ r: [0.085, 0.058], squash: [1, 1], colour: 'trousers' });
  if (/^Foot/.test(name)) return side({ r: [0.056, 0.042], squash: [1, 1], colour: 'trousers' });
  if (/^Toe/.test(name)) return side({ r: [0.045, 0.038], squash: [1.25, 0.8], colour: 'shoes', sole: true });
  return { r: [0.05, 0.04], squash: [1, 1], colour: 'shirt' };
}

/** Builds a skinned body for the skeleton; `update(positions, rotations)` poses it. */
export class Body {
  constructor(names, parents, offsets) {
    const n = names.length;
    // The rest pose: joints at their summed offsets (the root at its height above the ground),
    // every world rotation the identity, as BVH offsets define it.
    this.rest = [];
    for (let j = 0; j < n; j++) {
      const o = new THREE.Vector3(...offsets[j]);
      this.rest.push(parents[j] < 0 ? new THREE.Vector3(0, o.y, 0) : o.add(this.rest[parents[j]]));
    }
    const toes = names.map((name, j) => (/^Toe/.test(name) ? this.rest[j].y : Infinity));
    const restGround = Math.min(...toes) === Infinity ? 0 : Math.min(...toes) - 0.03;
    this.soleY = restGround + 0.004;

    const builder = { positions: [], colours: [], skinIndex: [], skinWeight: [], indices: [] };
    const children = names.map(() => []);
    parents.forEach((p, j) => { if (p >= 0) children[p].push(j); });
    for (let j = 0; j < n; j++) {
      const p = parents[j];
      if (p < 0) continue;
      const from = this.rest[p];
      const to = this.rest[j];
      if (from.distanceTo(to) < 0.02) continue;
      const spec = tubeFor(names[j]);
      const grand = parents[p];
      this.tube(builder, from, to, spec, { bone: p, startBone: grand >= 0 ? grand : p, endBone: j });
    }
    // End pieces: the head, hands and toe caps, along the bone that leads to them.
    names.forEach((name, j) => {
      const p = parents[j];
      if (p < 0 || children[j].length) return;
      const dir = this.rest[j].clone().sub(this.rest[p]).normalize();
      const at = (d) => this.rest[j].clone().addScaledVector(dir, d);
      if (/^Head/.test(name)) this.tube(builder, at(0.07), at(0.13), { r: [0.1, 0.095], squash: [0.9, 1], colour: 'skin' }, { bone: j });
      else if (/^Hand/.test(name)) this.tube(builder, at(0.02), at(0.08), { r: [0.04, 0.032], squash: [1.2, 0.6], colour: 'skin' }, { bone: j });
      else if (/^Toe/.test(name)) this.tube(builder, at(0), at(0.05), { r: [0.038, 0.03], squash: [1.25, 0.8], colour: 'shoes', sole: true }, { bone: j });
    });

    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute('position', new THREE.Float32BufferAttribute(builder.positions, 3));
    geometry.setAttribute('color', new THREE.Float32BufferAttribute(builder.colours, 3));
    geometry.setAttribute('skinIndex', new THREE.Uint16BufferAttribute(builder.skinIndex, 4));
    geometry.setAttribute('skinWeight', new THREE.Float32BufferAttribute(builder.skinWeight, 4));
    geometry.setIndex(builder.indices);
    geometry.computeVertexNormals();

    this.bones = names.map(() => {
      const bone = new THREE.Bone();
      bone.matrixAutoUpdate = false;
      bone.matrixWorldAutoUpdate = false;
      return bone;
    });
    const inverses = this.rest.map((p) => new THREE.Matrix4().makeTranslation(-p.x, -p.y, -p.z));
    const material = new THREE.MeshStandardMaterial({ vertexColors: true, roughness: 0.7, metalness: 0.0 });
    this.mesh = new THREE.SkinnedMesh(geometry, material);
    this.mesh.bind(new THREE.Skeleton(this.bones, inverses), new THREE.Matrix4());
    this.mesh.frustumCulled = false;
    this.mesh.castShadow = true;
    this.vertexCount = builder.positions.length / 3;
    // Start in the rest pose.
    this.bones.forEach((bone, j) => bone.matrixWorld.makeTranslation(this.rest[j].x, this.rest[j].y, this.rest[j].z));
  }

  /**
   * A tapered tube with round caps from `from` to `to` (rest pose), on `bones.bone`, blended
   * into `startBone` near its start and `endBone` near its end.
   */
  tube(b, from, to, spec, bones) {
    const axis = to.clone().sub(from);
    const length = axis.length();
    axis.divideScalar(length);
    let side = new THREE.Vector3(1, 0, 0);
    if (Math.abs(side.dot(axis)) > 0.9) side.set(0, 0, 1);
    side.addScaledVector(axis, -side.dot(axis)).normalize();
    const other = new THREE.Vector3().crossVectors(axis, side);
    const [r0, r1] = spec.r;
    const [sx, sy] = spec.squash;
    const colour = COLOURS[spec.colour];
    // Rings: (position along the axis in m, radius, blend parameter t in [0, 1]).
    const rings = [];
    for (let k = CAP_RINGS; k >= 1; k--) {
      const a = (k / (CAP_RINGS + 1)) * (Math.PI / 2);
      rings.push([-r0 * Math.sin(a) * 0.8, r0 * Math.cos(a), 0]);
    }
    for (let i = 0; i <= ALONG; i++) {
      const t = i / ALONG;
      rings.push([t * length, r0 + (r1 - r0) * t, t]);
    }
    for (let k = 1; k <= CAP_RINGS; k++) {
      const a = (k / (CAP_RINGS + 1)) * (Math.PI / 2);
      rings.push([length + r1 * Math.sin(a) * 0.8, r1 * Math.cos(a), 1]);
    }
    const first = b.positions.length / 3;
    const weightsAt = (t) => {
      const start = bones.startBone !== undefined && bones.startBone !== bones.bone && t < BLEND ? 0.5 * (1 - t / BLEND) : 0;
      const end = bones.endBone !== undefined && t > 1 - BLEND ? 0.5 * ((t - (1 - BLEND)) / BLEND) : 0;
      return [[bones.bone, 1 - start - end], [bones.startBone ?? bones.bone, start], [bones.endBone ?? bones.bone, end]];
    };
    const v = new THREE.Vector3();
    const pushVertex = (t) => {
      b.positions.push(v.x, v.y, v.z);
      b.colours.push(colour.r, colour.g, colour.b);
      const w = weightsAt(t);
      b.skinIndex.push(w[0][0], w[1][0], w[2][0], 0);
      b.skinWeight.push(w[0][1], w[1][1], w[2][1], 0);
    };
    for (const [along, radius, t] of rings) {
      for (let i = 0; i < AROUND; i++) {
        const a = (i / AROUND) * Math.PI * 2;
        v.copy(from).addScaledVector(axis, along)
          .addScaledVector(side, Math.cos(a) * radius * sx)
          .addScaledVector(other, Math.sin(a) * radius * sy);
        // Shoes: the lower half is pressed flat onto the rest pose's ground.
        if (spec.sole && v.y < from.y + (to.y - from.y) * t) v.y = Math.max(this.soleY, Math.min(v.y, this.soleY + 0.012));
        pushVertex(t);
      }
    }
    // Tips closing both caps.
    v.copy(from).addScaledVector(axis, -r0 * 0.8);
    if (spec.sole) v.y = Math.max(v.y, this.soleY);
    const startTip = b.positions.length / 3;
    pushVertex(0);
    v.copy(to).addScaledVector(axis, r1 * 0.8);
    if (spec.sole) v.y = Math.max(v.y, this.soleY);
    const endTip = b.positions.length / 3;
    pushVertex(1);
    for (let r = 0; r + 1 < rings.length; r++) {
      for (let i = 0; i < AROUND; i++) {
        const a = first + r * AROUND + i;
        const c = first + r * AROUND + ((i + 1) % AROUND);
        b.indices.push(a, c, a + AROUND, c, c + AROUND, a + AROUND);
      }
    }
    const last = first + (rings.length - 1) * AROUND;
    for (let i = 0; i < AROUND; i++) {
      b.indices.push(startTip, first + ((i + 1) % AROUND), first + i);
      b.indices.push(endTip, last + i, last + ((i + 1) % AROUND));
    }
  }

  /** Poses the body from world joint positions (3 floats each) and rotations (x, y, z, w each). */
  update(positions, rotations) {
    const p = new THREE.Vector3();
    const q = new THREE.Quaternion();
    const one = new THREE.Vector3(1, 1, 1);
    this.bones.forEach((bone, j) => {
      p.fromArray(positions, j * 3);
      q.fromArray(rotations, j * 4);
      bone.matrixWorld.compose(p, q, one);
    });
  }
}
