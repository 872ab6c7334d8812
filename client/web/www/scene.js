// A study scene drawn with three.js, readable on a tablet: walkable ground light, holes black,
// water blue, stones grey, planks brown (sinking as the rules say), buttons red until pressed
// then green, wind zones as translucent cyan with arrows, speed-limit zones yellow, rolling balls
// orange, goals as green spheres (the next one bright), and an arrow on the ground under the
// avatar pointing to the next goal while it is off screen. The scene's heights are the terrain
// (view.setTerrain); these meshes sit on top of it.
import * as THREE from 'three';

const COLOURS = {
  ground: '#d9d2b8', hole: '#111111', water: '#2f7fd6', stone: '#8b8f96', plank: '#8a5a2b',
  button: '#d63a2f', pressed: '#2fbf4a', wind: '#3fd0e0', limit: '#f2c230', ball: '#f07a1a',
  goal: '#27c24a', goalNext: '#6bff7d', arrow: '#ffffff',
};

const flat = (colour, opacity = 1) => new THREE.MeshStandardMaterial({
  color: colour, roughness: 0.9, transparent: opacity < 1, opacity, depthWrite: opacity >= 1,
});

/** A flat shape for an area (`rect`, `circle` or `path`) at height `y`. */
function areaMesh(area, y, material) {
  if (area.rect) {
    const [x0, z0] = area.rect.min_m;
    const [x1, z1] = area.rect.max_m;
    const mesh = new THREE.Mesh(new THREE.PlaneGeometry(x1 - x0, z1 - z0), material);
    mesh.rotation.x = -Math.PI / 2;
    mesh.position.set((x0 + x1) / 2, y, (z0 + z1) / 2);
    return mesh;
  }
  if (area.circle) {
    const mesh = new THREE.Mesh(new THREE.CircleGeometry(area.circle.radius_m, 40), material);
    mesh.rotation.x = -Math.PI / 2;
    mesh.position.set(area.circle.centre_m[0], y, area.circle.centre_m[1]);
    return mesh;
  }
  const group = new THREE.Group();
  const { points_m: points, width_m: width } = area.path;
  for (let i = 0; i + 1 < points.length; i++) {
    const [ax, az] = points[i];
    const [bx, bz] = points[i + 1];
    const length = Math.hypot(bx - ax, bz - az);
    const strip = new THREE.Mesh(new THREE.PlaneGeometry(width, length), material);
    // Flat on the ground first, then turned to the segment's direction.
    strip.rotation.order = 'YXZ';
    strip.rotation.y = Math.atan2(bx - ax, bz - az);
    strip.rotation.x = -Math.PI / 2;
    strip.position.set((ax + bx) / 2, y, (az + bz) / 2);
    group.add(strip);
    const joint = new THREE.Mesh(new THREE.CircleGeometry(width / 2, 24), material);
    joint.rotation.x = -Math.PI / 2;
    joint.position.set(bx, y, bz);
    group.add(joint);
  }
  return group;
}

export class SceneView {
  constructor(scene3d) {
    this.root = new THREE.Group();
    scene3d.add(this.root);
    this.scene = null;
    this.planks = [];
    this.buttons = [];
    this.goals = [];
    this.balls = [];
    this.ballMaterial = flat(COLOURS.ball);
    this.ballGeometry = null;
    const arrowShape = new THREE.Shape();
    arrowShape.moveTo(0, 0.9);
    arrowShape.lineTo(0.3, 0.45);
    arrowShape.lineTo(0.1, 0.45);
    arrowShape.lineTo(0.1, 0);
    arrowShape.lineTo(-0.1, 0);
    arrowShape.lineTo(-0.1, 0.45);
    arrowShape.lineTo(-0.3, 0.45);
    this.arrow = new THREE.Mesh(new THREE.ShapeGeometry(arrowShape), new THREE.MeshBasicMaterial({ color: COLOURS.arrow, transparent: true, opacity: 0.85, side: THREE.DoubleSide }));
    this.arrow.rotation.x = -Math.PI / 2;
    this.arrowHolder = new THREE.Group();
    this.arrowHolder.add(this.arrow);
    this.arrowHolder.visible = false;
    scene3d.add(this.arrowHolder);
  }

  /** Replaces what is drawn with `scene` (the parsed scene JSON). */
  setScene(scene) {
    this.root.clear();
    this.scene = scene;
    this.planks = [];
    this.buttons = [];
    this.goals = [];
    this.balls = [];
    const lift = 0.004;
    for (const area of scene.ground) this.root.add(areaMesh(area, lift, flat(COLOURS.ground)));
    // Holes are drawn black on top of the ground they cut (the pit below is the terrain's).
    for (const area of scene.holes ?? []) this.root.add(areaMesh(area, 0.01, flat(COLOURS.hole)));
    for (const area of scene.water ?? []) this.root.add(areaMesh(area, -0.12, flat(COLOURS.water, 0.85)));
    for (const stone of scene.stones ?? []) {
      const mesh = new THREE.Mesh(new THREE.CylinderGeometry(stone.radius_m, stone.radius_m * 1.15, 0.3, 28), flat(COLOURS.stone));
      mesh.position.set(stone.centre_m[0], -0.145, stone.centre_m[1]);
      this.root.add(mesh);
    }
    for (const plank of scene.planks ?? []) {
      const [x0, z0] = plank.min_m;
      const [x1, z1] = plank.max_m;
      const mesh = new THREE.Mesh(new THREE.BoxGeometry(x1 - x0, 0.08, z1 - z0), flat(COLOURS.plank));
      mesh.position.set((x0 + x1) / 2, -0.04, (z0 + z1) / 2);
      this.root.add(mesh);
      this.planks.push(mesh);
    }
    for (const button of scene.buttons ?? []) {
      const mesh = new THREE.Mesh(new THREE.CylinderGeometry(button.radius_m, button.radius_m, 0.04, 32), flat(COLOURS.button));
      mesh.position.set(button.centre_m[0], 0.02, button.centre_m[1]);
      this.root.add(mesh);
      this.buttons.push(mesh);
    }
    for (const wind of scene.wind ?? []) {
      this.root.add(areaMesh(wind.area, 0.02, flat(COLOURS.wind, 0.35)));
      const [px, pz] = wind.push_m_per_s;
      const r = wind.area.rect;
      if (r && Math.hypot(px, pz) > 0) {
        for (let z = r.min_m[1] + 1; z < r.max_m[1]; z += 2) {
          const arrow = new THREE.ArrowHelper(new THREE.Vector3(px, 0, pz).normalize(), new THREE.Vector3((r.min_m[0] + r.max_m[0]) / 2, 0.05, z), 1.2, COLOURS.wind, 0.4, 0.3);
          this.root.add(arrow);
        }
      }
    }
    for (const zone of scene.speed_limits ?? []) this.root.add(areaMesh(zone.area, 0.015, flat(COLOURS.limit, 0.4)));
    for (const lane of scene.obstacles ?? []) {
      const line = new THREE.Mesh(new THREE.PlaneGeometry(0.06, Math.hypot(lane.to_m[0] - lane.from_m[0], lane.to_m[1] - lane.from_m[1])), flat(COLOURS.ball, 0.5));
      line.rotation.x = -Math.PI / 2;
      line.position.set((lane.from_m[0] + lane.to_m[0]) / 2, 0.01, (lane.from_m[1] + lane.to_m[1]) / 2);
      this.root.add(line);
      this.ballGeometry = new THREE.SphereGeometry(lane.radius_m, 24, 16);
    }
    for (const goal of scene.goals) {
      const mesh = new THREE.Mesh(new THREE.SphereGeometry(goal.radius_m * 0.6, 28, 18), new THREE.MeshStandardMaterial({ color: COLOURS.goal, emissive: '#0a3a12', transparent: true, opacity: 0.8 }));
      mesh.position.set(goal.centre_m[0], goal.radius_m * 0.6 + 0.05, goal.centre_m[1]);
      this.root.add(mesh);
      this.goals.push(mesh);
    }
  }

  /**
   * Follows the stage (`stage` from the client's stage_json): sunk planks, pressed buttons,
   * rolling balls, the next goal, and the arrow under the avatar (`avatar` [x, y, z, heading])
   * toward an off-screen goal (`camera` decides what is on screen).
   */
  update(stage, avatar, camera) {
    if (!this.scene || !stage) return;
    const view = stage.view;
    view.plank_sink_m.forEach((sink, i) => { if (this.planks[i]) this.planks[i].position.y = -0.04 - sink; });
    view.buttons.forEach(([held, pressed], i) => {
      const mesh = this.buttons[i];
      if (!mesh) return;
      mesh.material.color.set(pressed ? COLOURS.pressed : COLOURS.button);
      mesh.scale.y = held > 0 && !pressed ? 0.4 : 1;
    });
    while (this.balls.length < view.balls_m.length && this.ballGeometry) {
      const ball = new THREE.Mesh(this.ballGeometry, this.ballMaterial);
      ball.castShadow = true;
      this.root.add(ball);
      this.balls.push(ball);
    }
    this.balls.forEach((ball, i) => {
      ball.visible = i < view.balls_m.length;
      if (ball.visible) ball.position.set(view.balls_m[i][0], this.ballGeometry.parameters.radius, view.balls_m[i][1]);
    });
    this.goals.forEach((mesh, i) => {
      const done = view.next_goal === null || i < view.next_goal;
      mesh.visible = !done;
      mesh.material.color.set(i === view.next_goal ? COLOURS.goalNext : COLOURS.goal);
    });
    const next = view.next_goal === null ? null : this.scene.goals[view.next_goal];
    this.arrowHolder.visible = false;
    if (next && next.arrow && avatar) {
      const target = new THREE.Vector3(next.centre_m[0], 0.3, next.centre_m[1]);
      const projected = target.clone().project(camera);
      const onScreen = Math.abs(projected.x) < 0.9 && Math.abs(projected.y) < 0.9 && projected.z < 1;
      if (!onScreen) {
        this.arrowHolder.visible = true;
        this.arrowHolder.position.set(avatar[0], avatar[1] + 0.03, avatar[2]);
        // The arrow's shape points +z in its holder; the holder turns it toward the goal.
        this.arrowHolder.rotation.y = Math.atan2(target.x - avatar[0], target.z - avatar[2]);
        this.arrow.rotation.set(-Math.PI / 2, 0, Math.PI);
      }
    }
  }
}
