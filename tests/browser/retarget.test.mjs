// Retargeted BVH files in three.js: `recell generate --target` onto each
// shipped rig (models/rigs) must load in three.js's BVHLoader with one bone
// per joint and end site of the rig, in the rig's order, and, played by an
// AnimationMixer, put every joint where recell's own forward kinematics
// (`recell positions`) puts it. The glTF rig (mixamo-blender.glb, its
// bones resting rotated under a scaled Armature node) loads in GLTFLoader,
// and the stream's quaternions set on its nodes as they come put every joint
// there too. Runs in Node, no browser needed.
//
//   cd tests/browser && npm ci && RECELL_BIN=../../target/release/recell node --test retarget.test.mjs

import assert from 'node:assert/strict';
import { execFileSync } from 'node:child_process';
import { mkdtempSync, readFileSync, rmSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { dirname, join, resolve } from 'node:path';
import { after, test } from 'node:test';
import { fileURLToPath } from 'node:url';
import { AnimationMixer, PropertyBinding, Vector3 } from 'three';
import { BVHLoader } from 'three/examples/jsm/loaders/BVHLoader.js';
import { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';

const here = dirname(fileURLToPath(import.meta.url));
const root = resolve(here, '../..');
const recell = process.env.RECELL_BIN ? resolve(process.env.RECELL_BIN) : resolve(root, 'target/release/recell');
const speech = resolve(root, 'tests/data/speech/mary.wav');
const work = mkdtempSync(join(tmpdir(), 'recell-retarget-'));
after(() => rmSync(work, { recursive: true, force: true }));

/** A float32 .npy file as rows. */
function readNpy(path) {
  const bytes = readFileSync(path);
  const headerLength = bytes.readUInt16LE(8);
  const header = bytes.subarray(10, 10 + headerLength).toString('latin1');
  const [rows, cols] = header.match(/'shape': \((\d+), (\d+),? ?\)/).slice(1).map(Number);
  assert.match(header, /'descr': '<f4'/);
  const data = new Float32Array(bytes.buffer.slice(bytes.byteOffset + 10 + headerLength, bytes.byteOffset + bytes.length));
  return Array.from({ length: rows }, (_, r) => data.subarray(r * cols, (r + 1) * cols));
}

/** Joint and end-site names of a BVH hierarchy, in file order. */
function hierarchyNames(text) {
  return [...text.split('MOTION')[0].matchAll(/^\s*(ROOT|JOINT)\s+(\S+)|^\s*(End) Site/gm)].map((m) => m[2] ?? 'ENDSITE');
}

for (const rig of ['mixamo-tpose.bvh', 'unity-apose.bvh']) {
  test(`a BVH retargeted onto ${rig} plays in three.js as recell computes it`, () => {
    const rigPath = resolve(root, 'models/rigs', rig);
    const bvh = join(work, `mary-${rig}`);
    const positions = join(work, `mary-${rig}.npy`);
    execFileSync(recell, ['generate', speech, '--target', rigPath, '-o', bvh], { stdio: 'pipe' });
    execFileSync(recell, ['positions', bvh, '-o', positions], { stdio: 'pipe' });

    const text = readFileSync(bvh, 'utf8');
    const { skeleton, clip } = new BVHLoader().parse(text);
    const names = hierarchyNames(readFileSync(rigPath, 'utf8'));
    assert.deepEqual(skeleton.bones.map((bone) => bone.name), names);
    const jointBones = skeleton.bones.filter((bone) => bone.name !== 'ENDSITE');
    const joints = names.filter((name) => name !== 'ENDSITE').length;
    assert.equal(clip.tracks.length, 2 * joints, 'a position and a rotation track per joint');

    // three.js binds tracks by node name, and ':' (mixamorig:Hips) is
    // reserved in its track paths: rename both sides as three's own
    // loaders do (GLTFLoader, FBXLoader), which any three.js client of a
    // Mixamo rig must do too.
    for (const bone of skeleton.bones) bone.name = PropertyBinding.sanitizeNodeName(bone.name);
    for (const track of clip.tracks) {
      const property = track.name.slice(track.name.lastIndexOf('.'));
      track.name = PropertyBinding.sanitizeNodeName(track.name.slice(0, -property.length)) + property;
    }
    const expected = readNpy(positions);
    const mixer = new AnimationMixer(skeleton.bones[0]);
    mixer.clipAction(clip).play();
    const frameTime = Number(text.match(/Frame Time:\s*(\S+)/)[1]);
    for (const frame of [0, Math.floor(expected.length / 2), expected.length - 1]) {
      mixer.setTime(frame * frameTime);
      skeleton.bones[0].updateMatrixWorld(true);
      jointBones.forEach((bone, index) => {
        const at = bone.getWorldPosition(new Vector3());
        const want = expected[frame].subarray(3 * index, 3 * index + 3);
        const off = Math.hypot(at.x - want[0], at.y - want[1], at.z - want[2]);
        assert.ok(off < 0.01, `${rig} frame ${frame} ${bone.name}: ${off} cm from recell's position`);
      });
    }
  });
}

test('poses retargeted onto a glTF rig set on its nodes put every joint where recell computes it', async () => {
  const rigPath = resolve(root, 'models/rigs/mixamo-blender.glb');
  const bvh = join(work, 'mary-glb.bvh');
  const jsonl = join(work, 'mary-glb.jsonl');
  const positions = join(work, 'mary-glb.npy');
  execFileSync(recell, ['generate', speech, '--target', rigPath, '-o', bvh], { stdio: 'pipe' });
  execFileSync(recell, ['generate', speech, '--target', rigPath, '--rotation', 'quat_xyzw', '-o', jsonl], { stdio: 'pipe' });
  execFileSync(recell, ['positions', bvh, '-o', positions], { stdio: 'pipe' });

  const bytes = readFileSync(rigPath);
  const gltf = await new GLTFLoader().parseAsync(bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.length), '');
  const names = hierarchyNames(readFileSync(bvh, 'utf8'));
  // GLTFLoader sanitises node names as it loads them (mixamorig:Hips -> mixamorigHips).
  const nodes = names.map((name) => gltf.scene.getObjectByName(PropertyBinding.sanitizeNodeName(name)));
  assert.ok(nodes.every(Boolean), 'every joint of the rig is a node of the loaded scene');
  const armatureScale = gltf.scene.getObjectByName('Armature').scale.x;
  assert.equal(armatureScale, 0.01);

  const poses = readFileSync(jsonl, 'utf8').trim().split('\n').map((line) => JSON.parse(line));
  const expected = readNpy(positions);
  assert.equal(poses.length, expected.length);
  for (const frame of [0, Math.floor(poses.length / 2), poses.length - 1]) {
    const { root: hips, rotations } = poses[frame];
    nodes[0].position.fromArray(hips);
    nodes.forEach((node, j) => node.quaternion.fromArray(rotations[j]));
    gltf.scene.updateMatrixWorld(true);
    nodes.forEach((node, index) => {
      const at = node.getWorldPosition(new Vector3()).divideScalar(armatureScale);
      const want = expected[frame].subarray(3 * index, 3 * index + 3);
      const off = Math.hypot(at.x - want[0], at.y - want[1], at.z - want[2]);
      assert.ok(off < 0.01, `frame ${frame} ${names[index]}: ${off} cm from recell's position`);
    });
  }
});
