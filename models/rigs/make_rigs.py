"""Makes the shipped target rigs from the Mixamo test rig.

    python3 models/rigs/make_rigs.py ../shared/data/bvh/test_freebvh.bvh models/rigs

- `mixamo-tpose.bvh`: the Mixamo rig's hierarchy as it is (mixamorig: names,
  T-pose, ZYX channels), with one frame at rest.
- `unity-apose.bvh`: the same bones under Unity humanoid names (LeftUpperArm,
  LeftThumbProximal, ...), in an A-pose (each arm below the shoulder turned
  40 degrees down about the forward axis), 8 % smaller, with XYZ channels: a
  second rig in another rest pose and another naming scheme.
- `mixamo-blender.glb`: the Mixamo rig as a glTF skin (skeleton only, no
  mesh) the way Blender exports one: every bone rests rotated so that its
  local +Y axis runs along the bone, its translation is along its parent's
  +Y, and the joints hang under an "Armature" node scaled 0.01 (centimetre
  joints in a metre scene). It stands exactly as mixamo-tpose.bvh does.

The hierarchy of test_freebvh.bvh comes from bvhtoolbox (MIT licence,
../shared/data/bvh/LICENSE-bvhtoolbox). Standard library only.
"""

import json
import math
import re
import struct
import sys
from pathlib import Path

A_POSE_DEGREES = 40.0
SCALE = 0.92

UNITY_NAMES = {
    "Spine1": "Chest",
    "Spine2": "UpperChest",
    "HeadTop_End": "HeadTop",
    "Arm": "UpperArm",
    "ForeArm": "LowerArm",
    "UpLeg": "UpperLeg",
    "Leg": "LowerLeg",
    "ToeBase": "Toes",
}
FINGER_SEGMENTS = {"1": "Proximal", "2": "Intermediate", "3": "Distal"}


class Joint:
    def __init__(self, name, parent, offset, channels):
        self.name = name
        self.parent = parent
        self.offset = offset
        self.channels = channels
        self.end_site = None
        self.children = []


def read_hierarchy(path):
    """The joints of a BVH file's HIERARCHY, parents first."""
    words = Path(path).read_text().split("MOTION")[0].split()
    joints, stack, at, pending_end = [], [], 0, False
    while at < len(words):
        word = words[at]
        if word in ("ROOT", "JOINT"):
            parent = stack[-1] if stack else None
            joint = Joint(words[at + 1], parent, None, [])
            if parent is not None:
                parent.children.append(joint)
            joints.append(joint)
            stack.append(joint)
            at += 2
        elif word == "End":
            pending_end = True
            at += 2
        elif word == "OFFSET":
            offset = [float(v) for v in words[at + 1 : at + 4]]
            if pending_end:
                stack[-1].end_site = offset
            else:
                stack[-1].offset = offset
            at += 4
        elif word == "CHANNELS":
            count = int(words[at + 1])
            stack[-1].channels = words[at + 2 : at + 2 + count]
            at += 2 + count
        elif word == "}":
            if pending_end:
                pending_end = False
            else:
                stack.pop()
            at += 1
        else:
            at += 1
    return joints


def unity_name(mixamo_name):
    name = mixamo_name.removeprefix("mixamorig:")
    side, core = "", name
    for prefix in ("Left", "Right"):
        if name.startswith(prefix):
            side, core = prefix, name[len(prefix) :]
    finger = re.fullmatch(r"Hand(Thumb|Index|Middle|Ring|Pinky)([123])", core)
    if finger:
        digit = finger.group(1).replace("Pinky", "Little")
        return side + digit + FINGER_SEGMENTS[finger.group(2)]
    return side + UNITY_NAMES.get(core, core)


def turned_about_z(vector, degrees):
    angle = math.radians(degrees)
    x, y, z = vector
    return [
        x * math.cos(angle) - y * math.sin(angle),
        x * math.sin(angle) + y * math.cos(angle),
        z,
    ]


def below(joint, ancestor_name):
    while joint.parent is not None:
        joint = joint.parent
        if joint.name == ancestor_name:
            return True
    return False


def unity_apose(joints):
    """The Unity-named, A-posed, scaled copy of a Mixamo hierarchy."""
    for joint in joints:
        turn = 0.0
        if below(joint, "mixamorig:LeftArm"):
            turn = -A_POSE_DEGREES
        elif below(joint, "mixamorig:RightArm"):
            turn = A_POSE_DEGREES
        joint.offset = [SCALE * v for v in turned_about_z(joint.offset, turn)]
        if joint.end_site is not None:
            joint.end_site = [SCALE * v for v in turned_about_z(joint.end_site, turn)]
        rotations = ["Xrotation", "Yrotation", "Zrotation"]
        positions = ["Xposition", "Yposition", "Zposition"]
        joint.channels = positions + rotations if joint.parent is None else rotations
    for joint in joints:
        joint.name = unity_name(joint.name)
    return joints


def write_bvh(joints, path):
    lines = ["HIERARCHY"]

    def write(joint, depth):
        pad = "  " * depth
        kind = "ROOT" if joint.parent is None else "JOINT"
        lines.append(f"{pad}{kind} {joint.name}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {' '.join(f'{v:.6f}' for v in joint.offset)}")
        lines.append(
            f"{pad}  CHANNELS {len(joint.channels)} {' '.join(joint.channels)}"
        )
        for child in joint.children:
            write(child, depth + 1)
        if joint.end_site is not None:
            lines.append(f"{pad}  End Site")
            lines.append(f"{pad}  {{")
            lines.append(
                f"{pad}    OFFSET {' '.join(f'{v:.6f}' for v in joint.end_site)}"
            )
            lines.append(f"{pad}  }}")
        lines.append(f"{pad}}}")

    write(joints[0], 0)
    channel_count = sum(len(j.channels) for j in joints)
    lines += [
        "MOTION",
        "Frames: 1",
        "Frame Time: 0.0333333",
        " ".join(["0.000000"] * channel_count),
    ]
    Path(path).write_text("\n".join(lines) + "\n")


def quaternion_product(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]


def conjugate(q):
    return [-q[0], -q[1], -q[2], q[3]]


def rotated(q, v):
    x, y, z, _ = quaternion_product(quaternion_product(q, [*v, 0.0]), conjugate(q))
    return [x, y, z]


def arc(a, b):
    """The shortest rotation (a quaternion) turning unit vector a onto unit vector b."""
    cross = [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
    q = [*cross, 1.0 + sum(x * y for x, y in zip(a, b))]
    if q[3] < 1e-9:  # opposite: a half turn about any axis across a
        q = [1.0, 0.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 0.0, 1.0, 0.0]
    norm = math.sqrt(sum(x * x for x in q))
    return [x / norm for x in q]


def unit(v):
    length = math.sqrt(sum(x * x for x in v))
    return [x / length for x in v] if length > 1e-9 else None


def blender_rest_rotations(joints):
    """Per joint, its world rest rotation with +Y turned along its bone (to its
    first child; a leaf keeps its parent's), by the shortest arc from the
    parent's."""
    world = {}
    for joint in joints:
        parent = world[joint.parent.name] if joint.parent else [0.0, 0.0, 0.0, 1.0]
        bone = unit(joint.children[0].offset) if joint.children else None
        if bone is None:
            world[joint.name] = parent
        else:
            world[joint.name] = quaternion_product(
                arc(rotated(parent, [0.0, 1.0, 0.0]), bone), parent
            )
    return world


def write_glb(joints, path):
    """A skeleton-only GLB of the hierarchy, its bones resting as Blender's do."""
    world = blender_rest_rotations(joints)
    identity = [0.0, 0.0, 0.0, 1.0]
    index = {joint.name: 1 + at for at, joint in enumerate(joints)}
    nodes = [{"name": "Armature", "scale": [0.01, 0.01, 0.01], "children": [1]}]
    for joint in joints:
        parent = world[joint.parent.name] if joint.parent else identity
        node = {
            "name": joint.name,
            "translation": rotated(conjugate(parent), joint.offset),
            "rotation": quaternion_product(conjugate(parent), world[joint.name]),
        }
        if joint.children:
            node["children"] = [index[child.name] for child in joint.children]
        nodes.append(node)
    document = {
        "asset": {"version": "2.0", "generator": "recell models/rigs/make_rigs.py"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": nodes,
        "skins": [
            {"name": "mixamorig", "skeleton": 1, "joints": list(range(1, len(nodes)))}
        ],
    }
    text = json.dumps(document, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    chunk = struct.pack("<I4s", len(text), b"JSON") + text
    Path(path).write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(chunk)) + chunk)


def main():
    source, out = sys.argv[1], Path(sys.argv[2])
    write_bvh(read_hierarchy(source), out / "mixamo-tpose.bvh")
    write_bvh(unity_apose(read_hierarchy(source)), out / "unity-apose.bvh")
    write_glb(read_hierarchy(source), out / "mixamo-blender.glb")


if __name__ == "__main__":
    main()
