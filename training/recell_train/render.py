"""Pictures of motion: stick figures from a BVH file's joint positions, a row
of frames from the front and from the side, saved as one PNG."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from recell_train import recell  # noqa: E402

# The bone from the world origin to the pelvis and the face and tongue
# helpers clutter a small picture.
HIDDEN = ("b_root", "tongue", "teeth", "jaw", "eye", "p_navel", "p_l_delt")


def parents_of(skeleton_json: Path) -> tuple[list[str], list[int]]:
    joints = json.loads(skeleton_json.read_text())["joints"]
    names = [j["name"] for j in joints]
    return names, [names.index(j["parent"]) if j["parent"] else -1 for j in joints]


def render(bvh: Path, skeleton_json: Path, output: Path, start: float, seconds: float, count: int) -> None:
    positions = recell.joint_positions(bvh)
    names, parents = parents_of(skeleton_json)
    frames = np.linspace(start * 30, min((start + seconds) * 30, len(positions) - 1), count).astype(int)
    fig, axes = plt.subplots(2, count, figsize=(1.6 * count, 6.4))
    for column, frame in enumerate(frames):
        for row, (horizontal, label) in enumerate([(0, "front"), (2, "side")]):
            ax = axes[row, column]
            p = positions[frame]
            for child, parent in enumerate(parents):
                if parent < 0 or any(h in names[child] for h in HIDDEN):
                    continue
                # The figure faces +Z: from the front its left (+X) is on the right.
                ax.plot(p[[parent, child], horizontal], p[[parent, child], 1], color="#234", linewidth=1.4)
            ax.set_xlim(-60, 60)
            ax.set_ylim(0, 185)
            ax.set_aspect("equal")
            ax.axis("off")
            if row == 0:
                ax.set_title(f"{frame / 30:.1f} s", fontsize=8)
            if column == 0:
                ax.text(-58, 178, label, fontsize=8)
    fig.tight_layout()
    fig.savefig(output, dpi=80)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("bvh", type=Path)
    parser.add_argument("--skeleton", type=Path, required=True, help="the skeleton JSON of the BVH")
    parser.add_argument("-o", "--output", type=Path, required=True, help="PNG to write")
    parser.add_argument("--start", type=float, default=0.0, help="first second shown")
    parser.add_argument("--seconds", type=float, default=4.0, help="span of time shown")
    parser.add_argument("--frames", type=int, default=8, help="pictures in the row")
    args = parser.parse_args()
    render(args.bvh, args.skeleton, args.output, args.start, args.seconds, args.frames)


if __name__ == "__main__":
    main()
