"""A synthetic indoor registration pair: the room, the two depth cameras and their views, and its alignment.

1. Draw one pair of ``pcreg.data.synthetic.SyntheticScenes`` (a random room with furniture, two depth
   cameras, ray-cast Kinect-like depth images voxelized at 2.5 cm) and print its size, overlap and pose.
2. Draw the room from above and from the side: both views in room coordinates, the cameras and their
   viewing directions (``synthetic_scene.png``).
3. Augment it with CAST's 3DMatch training rotation (``pcreg.data.augment``), batch it with
   ``pcreg.data.collate.collate_pairs``, and draw the augmented pair before and after applying its
   ground truth (``pcreg.viz.render_registration``, ``synthetic_pair.png``).

Outputs go to the folder in ``PCREG_EXAMPLES_OUT`` if set, else ``examples/out/``.
Run: ``python examples/synthetic_scene.py``
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from pcreg.data.augment import AUGMENTATION_PRESETS, AugmentedPairs
from pcreg.data.collate import collate_pairs
from pcreg.data.synthetic import SyntheticScenes
from pcreg.geometry import apply_transform
from pcreg.viz import SOURCE_COLOR, TARGET_COLOR, render_registration


def draw_scene(pair, path: Path) -> None:
    """Top and side views of a pair's two clouds in room coordinates, with the cameras."""
    size = pair.extras["room_size"]
    target = apply_transform(pair.target, pair.extras["T_world_target"])
    source = apply_transform(pair.source, pair.extras["T_world_source"])
    fig = Figure(figsize=(12, 5.5))
    FigureCanvasAgg(fig)
    for ax, (i, j), label in zip(fig.subplots(1, 2), [(0, 1), (0, 2)], ["top view (x, y)", "side view (x, z)"]):
        ax.scatter(target[:, i], target[:, j], s=0.3, c=TARGET_COLOR, label="target view")
        ax.scatter(source[:, i], source[:, j], s=0.3, c=SOURCE_COLOR, label="source view", alpha=0.5)
        box = [[0, 0], [size[i], 0], [size[i], size[j]], [0, size[j]], [0, 0]]
        ax.plot(*np.array(box).T, "k--", lw=0.8)
        for key, colour in (("T_world_target_camera", TARGET_COLOR), ("T_world_source_camera", SOURCE_COLOR)):
            T = pair.extras[key]
            c, f = T[:3, 3], T[:3, 2]  # camera centre and viewing direction (camera z axis)
            ax.plot(c[i], c[j], "o", color=colour, mec="k")
            ax.arrow(c[i], c[j], 0.8 * f[i], 0.8 * f[j], width=0.02, color=colour)
        ax.set_aspect("equal")
        ax.set_title(label)
        ax.set_xlabel("m")
    fig.axes[0].legend(loc="upper right", markerscale=15)
    fig.suptitle(f"{pair.name}: overlap {pair.overlap:.2f}, objects: {', '.join(pair.extras['objects'])}")
    fig.savefig(path, dpi=90)


def main() -> None:
    out = Path(os.environ.get("PCREG_EXAMPLES_OUT") or Path(__file__).resolve().parent / "out")
    out.mkdir(parents=True, exist_ok=True)

    scenes = SyntheticScenes(10, overlap_range=(0.3, 0.9), random_state=4)
    start = time.perf_counter()
    pair = scenes[0]
    print(f"rendered {pair.name} in {time.perf_counter() - start:.2f} s: source {len(pair.source)} points, "
          f"target {len(pair.target)} points, overlap {pair.overlap:.3f}")
    print("T_target_source =\n", pair.T_target_source.round(3))
    draw_scene(pair, out / "synthetic_scene.png")

    train = AugmentedPairs(scenes, AUGMENTATION_PRESETS["3dmatch"], random_state=0)
    batch = collate_pairs([train[0], train[1]])
    print(f"batch of {batch.batch_size}: points {tuple(batch.points.shape)}, lengths {batch.lengths.tolist()}")
    target, source = batch.split()[0]
    render_registration(source.numpy(), target.numpy(), batch.T_target_source[0].numpy(),
                        out / "synthetic_pair.png", title=f"{batch.names[0]} (augmented)")
    print(f"wrote {out / 'synthetic_scene.png'} and {out / 'synthetic_pair.png'}")


if __name__ == "__main__":
    main()
