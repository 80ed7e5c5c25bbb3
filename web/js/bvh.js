// What was just generated, as a BVH file on the stream's skeleton (the GENEA
// one or a retargeted rig): the hierarchy from `ready.skeleton`, one motion
// line per received frame (the root's position, every other joint's offset as
// its position channels, the Euler angles in each joint's channel order), as
// `recell generate` writes it.

import { Euler, Quaternion } from 'three';

const DEG = Math.PI / 180;

function hierarchy(joints) {
  const children = new Map(joints.map((joint) => [joint.name, []]));
  joints.forEach((joint) => joint.parent !== null && children.get(joint.parent).push(joint));
  const lines = ['HIERARCHY'];
  const write = (joint, depth) => {
    const pad = '\t'.repeat(depth);
    lines.push(`${pad}${depth === 0 ? 'ROOT' : 'JOINT'} ${joint.name}`, `${pad}{`);
    lines.push(`${pad}\tOFFSET ${joint.offset.map(number).join(' ')}`);
    lines.push(`${pad}\tCHANNELS ${joint.channels.length} ${joint.channels.join(' ')}`);
    for (const child of children.get(joint.name)) write(child, depth + 1);
    if (joint.end_site) {
      lines.push(`${pad}\tEnd Site`, `${pad}\t{`, `${pad}\t\tOFFSET ${joint.end_site.map(number).join(' ')}`, `${pad}\t}`);
    }
    lines.push(`${pad}}`);
  };
  joints.filter((joint) => joint.parent === null).forEach((root) => write(root, 0));
  return lines;
}

function number(value) {
  return Number(value.toFixed(6)).toString();
}

/**
 * The Euler order of a joint's rotation channels, e.g. 'ZXY'; axes without a
 * channel follow in X, Y, Z order (as recell reads a skeleton).
 */
function rotationOrder(channels) {
  const axes = channels.filter((c) => c.endsWith('rotation')).map((c) => c[0]);
  return [...axes, ...['X', 'Y', 'Z'].filter((axis) => !axes.includes(axis))].join('');
}

/**
 * Joint j's angles (degrees) by axis in its own Euler order, from the
 * received z, x, y degrees (intrinsic ZXY); GENEA's joints are ZXY already.
 */
function anglesByAxis(rotations, j, order) {
  const [z, x, y] = rotations.slice(3 * j, 3 * j + 3);
  if (order === 'ZXY') return { X: x, Y: y, Z: z };
  const quaternion = new Quaternion().setFromEuler(new Euler(x * DEG, y * DEG, z * DEG, 'ZXY'));
  const euler = new Euler().setFromQuaternion(quaternion, order);
  return { X: euler.x / DEG, Y: euler.y / DEG, Z: euler.z / DEG };
}

function motionLine(joints, pose) {
  const values = [];
  joints.forEach((joint, j) => {
    const angles = anglesByAxis(pose.rotations, j, rotationOrder(joint.channels));
    for (const channel of joint.channels) {
      if (channel.endsWith('position')) {
        const axis = 'XYZ'.indexOf(channel[0]);
        values.push(j === 0 ? pose.root[axis] : joint.offset[axis]);
      } else {
        values.push(angles[channel[0]]);
      }
    }
  });
  return values.map(number).join(' ');
}

/** BVH text of `poses` (frames in order, Euler degrees) on `skeleton`. */
export function toBvh(skeleton, fps, poses) {
  const lines = hierarchy(skeleton.joints);
  lines.push('MOTION', `Frames: ${poses.length}`, `Frame Time: ${number(1 / fps)}`);
  for (const pose of poses) lines.push(motionLine(skeleton.joints, pose));
  return `${lines.join('\n')}\n`;
}
