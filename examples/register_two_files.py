"""Register two point cloud files in five lines, then check the answer and draw it.

The two files are the bundled real LiDAR frames; any pair of .ply/.pcd/.xyz/.npy/.bin files works.
Run: ``python examples/register_two_files.py``
"""

import os
from pathlib import Path

from pcreg.data import sample_path
from pcreg.registration import FPFHRansacRegistrator

source, target = sample_path("lidar_pair", "source.ply"), sample_path("lidar_pair", "target.ply")
result = FPFHRansacRegistrator(voxel_size=0.3, random_state=0).register(source, target)
print(result.transformation)

# --- beyond the five lines: errors against the ground truth, and a picture -------------------------------
from pcreg.io import read_points, read_transform  # noqa: E402
from pcreg.metrics import rotation_error, translation_error  # noqa: E402
from pcreg.viz import render_registration  # noqa: E402

T_gt = read_transform(sample_path("lidar_pair", "T_target_source.txt"))
print(f"RRE {rotation_error(result.transformation, T_gt):.3f} deg, RTE {translation_error(result.transformation, T_gt):.3f} m, "
      f"fitness {result.fitness:.3f}, total {result.info['timings']['total'] * 1e3:.0f} ms")
out = Path(os.environ.get("PCREG_EXAMPLES_OUT", Path(__file__).parent / "out"))
out.mkdir(parents=True, exist_ok=True)
png = render_registration(read_points(source), read_points(target), result.transformation, out / "register_two_files.png",
                          title="FPFH + RANSAC + ICP on two LiDAR frames")
print(f"wrote {png}")
