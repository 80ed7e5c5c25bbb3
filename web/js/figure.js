// The figure: a joint hierarchy built from `ready.skeleton` (names, parents,
// offsets in centimetres), the GENEA skeleton or a retargeted rig (Mixamo,
// Unity humanoid names), posed from the stream's frames (`euler_zxy_deg`:
// intrinsic Z, X, Y degrees whatever the joint's BVH channel order), drawn with
// three.js as a lit body (capsules for bones, spheres at the joints, a head, a
// floor). Poses are kept as quaternions so that rendering at 60 fps can
// interpolate between the 30 fps frames.

import * as THREE from 'three';

const DEG = Math.PI / 180;

// Parts inside the head or helpers (GENEA's and the usual rigs'): not drawn.
const HIDDEN = /tongue|teeth|jaw|eye|_null$|^p_navel$|^p_l_delt$|headtop/i;

// Bone radius (cm) by the name of the joint the bone leads to, first match
// first: GENEA names (b_l_forearm), Mixamo's (mixamorig:LeftForeArm) and
// Unity's (LeftLowerArm).
const RADII = [
  [/spine|chest/i, 9],
  [/neck/i, 6],
  [/head$/i, 5],
  [/shoulder$/i, 5],
  [/forearm$|lowerarm$/i, 4.4],
  [/_scap$|arm$|_arm_twist$/i, 4.6],
  [/_wrist_twist$/, 3.4],
  [/_wrist$|hand$/i, 2.8],
  [/(index|middle|ring|pinky|little)(1|proximal)$/i, 1.3],
  [/thumb/i, 1.1],
  [/(index|middle|ring|pinky|little)([23]|intermediate|distal)$/i, 0.9],
  [/upleg$|upperleg$/i, 7.5],
  [/leg$/i, 7],
  [/_foot_twist$|foot$|toes$|toebase$/i, 5],
];

// End sites drawn as a bone: toes and finger tips.
const TIPS = /foot|toe|(index|middle|ring|pinky|little|thumb)(3|distal)$/i;

function radiusFor(name) {
  return RADII.find(([pattern]) => pattern.test(name))?.[1] ?? 1;
}


/** A pose as the figure stores it: the root position and one quaternion per joint. */
export class StoredPose {
  constructor(frame, root, quaternions) {
    this.frame = frame;
    this.root = root;
    this.quaternions = quaternions; // Float32Array, 4 per joint
  }
}

/** The joint hierarchy alone: posing and forward kinematics, no meshes. */
export class Rig {
  constructor(skeleton) {
    this.joints = skeleton.joints;
    this.nodes = [];
    this.byName = new Map();
    this.root = new THREE.Group();
    this.joints.forEach((joint, index) => {
      const node = new THREE.Object3D();
      node.name = joint.name;
      node.position.fromArray(joint.offset);
      // A glTF rig rests with its bones turned; poses replace it with absolute rotations.
      if (joint.rest_rotation) node.quaternion.fromArray(joint.rest_rotation);
      const parent = joint.parent === null ? this.root : this.nodes[this.byName.get(joint.parent)];
      if (!parent) throw new Error(`skeleton: joint ${joint.name} names an unknown parent ${joint.parent}`);
      parent.add(node);
      this.nodes.push(node);
      this.byName.set(joint.name, index);
    });
    this._euler = new THREE.Euler();
    this._quaternion = new THREE.Quaternion();
    this._other = new THREE.Quaternion();
  }

  /** A received frame (`euler_zxy_deg`: z, x, y degrees per joint) as a StoredPose. */
  store(pose) {
    const quaternions = new Float32Array(this.joints.length * 4);
    const r = pose.rotations;
    this.joints.forEach((_, j) => {
      this._euler.set(r[3 * j + 1] * DEG, r[3 * j + 2] * DEG, r[3 * j] * DEG, 'ZXY');
      this._quaternion.setFromEuler(this._euler).toArray(quaternions, 4 * j);
    });
    return new StoredPose(pose.frame, Float32Array.from(pose.root), quaternions);
  }

  /** Poses the hierarchy between two stored poses (alpha 0 = a, 1 = b). */
  pose(a, b = a, alpha = 0) {
    const rootNode = this.nodes[0];
    rootNode.position.set(
      a.root[0] + (b.root[0] - a.root[0]) * alpha,
      a.root[1] + (b.root[1] - a.root[1]) * alpha,
      a.root[2] + (b.root[2] - a.root[2]) * alpha,
    );
    this.nodes.forEach((node, j) => {
      this._quaternion.fromArray(a.quaternions, 4 * j);
      if (alpha > 0) this._quaternion.slerp(this._other.fromArray(b.quaternions, 4 * j), alpha);
      node.quaternion.copy(this._quaternion);
    });
    this.root.updateMatrixWorld(true);
  }

  /** World position (cm) of a joint after `pose`. */
  position(name, target = new THREE.Vector3()) {
    return this.nodes[this.byName.get(name)].getWorldPosition(target);
  }
}

/** The rig with a body drawn on it, and the scene around it. */
export class Figure extends Rig {
  constructor(skeleton) {
    super(skeleton);
    const skin = new THREE.MeshStandardMaterial({ color: 0xc9a27e, roughness: 0.6 });
    const jointMaterial = new THREE.MeshStandardMaterial({ color: 0xb48c6c, roughness: 0.6 });
    const worldRoot = /world|^root$/i.test(this.joints[0].name);
    this.joints.forEach((joint, index) => {
      if (HIDDEN.test(joint.name) || joint.parent === null) return;
      const parentIndex = this.byName.get(joint.parent);
      if (parentIndex === 0 && worldRoot) return; // GENEA's body_world is not a body part
      const radius = radiusFor(joint.name);
      this.#bone(this.nodes[parentIndex], new THREE.Vector3(...joint.offset), radius, skin);
      this.#ball(this.nodes[index], radius, jointMaterial);
      if (joint.end_site && TIPS.test(joint.name)) {
        this.#bone(this.nodes[index], new THREE.Vector3(...joint.end_site), radius * 0.8, skin);
      }
    });
    const head = this.joints.findIndex((joint) => /head$/i.test(joint.name));
    if (head >= 0) {
      const skull = new THREE.Mesh(new THREE.SphereGeometry(10, 24, 16), skin);
      skull.scale.set(0.85, 1.05, 0.95);
      skull.position.set(0, 10, 2.5);
      skull.castShadow = true;
      this.nodes[head].add(skull);
    }
  }

  #bone(parent, offset, radius, material) {
    const length = offset.length();
    if (length < 0.5) return;
    const mesh = new THREE.Mesh(new THREE.CapsuleGeometry(radius, Math.max(0.01, length - radius), 4, 12), material);
    mesh.position.copy(offset).multiplyScalar(0.5);
    mesh.quaternion.setFromUnitVectors(new THREE.Vector3(0, 1, 0), offset.clone().normalize());
    mesh.castShadow = true;
    parent.add(mesh);
  }

  #ball(node, radius, material) {
    const mesh = new THREE.Mesh(new THREE.SphereGeometry(radius, 12, 8), material);
    mesh.castShadow = true;
    node.add(mesh);
  }
}

/** Renderer, camera, lights, floor and orbit controls around a figure. */
export class Stage {
  constructor(canvas, OrbitControls) {
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    this.renderer.shadowMap.enabled = true;
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0xeef1f5);
    this.camera = new THREE.PerspectiveCamera(35, 1, 5, 5000);
    this.camera.position.set(110, 135, 440);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.target.set(0, 92, 0);
    this.controls.enableDamping = true;
    this.controls.update();
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x8d8d8d, 1.6));
    const sun = new THREE.DirectionalLight(0xffffff, 2.2);
    sun.position.set(150, 300, 200);
    sun.castShadow = true;
    sun.shadow.camera.left = sun.shadow.camera.bottom = -150;
    sun.shadow.camera.right = sun.shadow.camera.top = 150;
    sun.shadow.mapSize.set(1024, 1024);
    this.scene.add(sun);
    const floor = new THREE.Mesh(
      new THREE.CircleGeometry(220, 48),
      new THREE.MeshStandardMaterial({ color: 0xd5dae1, roughness: 0.9 }),
    );
    floor.rotation.x = -Math.PI / 2;
    floor.receiveShadow = true;
    this.scene.add(floor);
    const grid = new THREE.GridHelper(440, 22, 0xb0b8c4, 0xc4cad3);
    grid.position.y = 0.05;
    this.scene.add(grid);
    this.figure = null;
  }

  show(figure) {
    if (this.figure) this.scene.remove(this.figure.root);
    this.figure = figure;
    this.scene.add(figure.root);
  }

  resize() {
    const canvas = this.renderer.domElement;
    const { clientWidth: width, clientHeight: height } = canvas;
    if (canvas.width !== Math.floor(width * this.renderer.getPixelRatio()) || canvas.height !== Math.floor(height * this.renderer.getPixelRatio())) {
      this.renderer.setSize(width, height, false);
      this.camera.aspect = width / Math.max(1, height);
      this.camera.updateProjectionMatrix();
    }
  }

  render() {
    this.resize();
    this.controls.update();
    this.renderer.render(this.scene, this.camera);
  }

  /** The figure's box on the page, in CSS pixels (for tests and screenshots). */
  figureBox() {
    if (!this.figure) return null;
    const box = new THREE.Box3().setFromObject(this.figure.root);
    const rect = this.renderer.domElement.getBoundingClientRect();
    const corners = [];
    for (const x of [box.min.x, box.max.x]) for (const y of [box.min.y, box.max.y]) for (const z of [box.min.z, box.max.z]) {
      const p = new THREE.Vector3(x, y, z).project(this.camera);
      corners.push([rect.left + ((p.x + 1) / 2) * rect.width, rect.top + ((1 - p.y) / 2) * rect.height]);
    }
    const xs = corners.map((c) => c[0]);
    const ys = corners.map((c) => c[1]);
    const left = Math.max(rect.left, Math.min(...xs));
    const top = Math.max(rect.top, Math.min(...ys));
    const right = Math.min(rect.right, Math.max(...xs));
    const bottom = Math.min(rect.bottom, Math.max(...ys));
    return { x: left, y: top, width: right - left, height: bottom - top };
  }
}
