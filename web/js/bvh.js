// What was just generated, as a BVH file on the stream's skeleton: the
// hierarchy from `ready.skeleton`, one motion line per received frame (the
// root's position, every other joint's offset as its position channels, the
// Euler angles in channel order), as `recell generate` writes it.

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

function motionLine(joints, pose) {
  const values = [];
  joints.forEach((joint, j) => {
    let rotation = 0;
    for (const channel of joint.channels) {
      if (channel.endsWith('position')) {
        const axis = 'XYZ'.indexOf(channel[0]);
        values.push(j === 0 ? pose.root[axis] : joint.offset[axis]);
      } else {
        values.push(pose.rotations[3 * j + rotation++]);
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
