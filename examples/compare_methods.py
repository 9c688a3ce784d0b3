"""Classical registration methods side by side on the same pairs, with a table.

Pairs are cut from the bundled real LiDAR frames by :class:`pcreg.data.ScanPairs` (partial overlapping
views, independent resampling, noise, large random motion). Each method registers every pair; the table
gives registration recall (RRE < 15 deg, RTE < 12 voxels), median errors and median time.
Run: ``python examples/compare_methods.py``
"""

from __future__ import annotations

import time

import numpy as np

from pcreg.data import ScanPairs, load_lidar_pair
from pcreg.metrics import rotation_error, translation_error
from pcreg.registration import FPFHRansacRegistrator, ICPRegistrator, RegistrationPipeline

VOXEL = 0.3
pair = load_lidar_pair()
pairs = ScanPairs([pair.source, pair.target], num_pairs=6, overlap_range=(0.4, 0.9), voxel_size=VOXEL,
                  max_rotation=180.0, random_state=0)

methods = {
    "FPFH + pcreg RANSAC + ICP": FPFHRansacRegistrator(voxel_size=VOXEL, random_state=0),
    "FPFH + Open3D RANSAC + ICP": FPFHRansacRegistrator(voxel_size=VOXEL, engine="open3d", random_state=0),
    "FPFH + pcreg RANSAC, no ICP": FPFHRansacRegistrator(voxel_size=VOXEL, refine=None, random_state=0),
    "ICP alone (from identity)": ICPRegistrator(voxel_size=VOXEL),
    "pipeline: RANSAC, then fine ICP": RegistrationPipeline([
        ("coarse", FPFHRansacRegistrator(voxel_size=2 * VOXEL, refine=None, random_state=0)),
        ("fine", ICPRegistrator(voxel_size=VOXEL / 2, max_correspondence_distance=3 * VOXEL)),
    ]),
}

warm = pairs[0]
for reg in methods.values():  # compile numba kernels before timing
    reg.register(warm.source[::20], warm.target[::20])

print(f"{len(pairs)} pairs, overlap {min(p.overlap for p in pairs):.2f}-{max(p.overlap for p in pairs):.2f}, voxel {VOXEL} m\n")
print(f"{'method':34s} {'recall':>7s} {'med RRE':>8s} {'med RTE':>8s} {'med time':>9s}")
for name, reg in methods.items():
    rre, rte, times = [], [], []
    for p in pairs:
        t0 = time.perf_counter()
        T = reg.predict(p.source, p.target)
        times.append(time.perf_counter() - t0)
        rre.append(rotation_error(T, p.T_target_source))
        rte.append(translation_error(T, p.T_target_source))
    ok = (np.array(rre) < 15.0) & (np.array(rte) < 12 * VOXEL)
    print(f"{name:34s} {ok.mean():7.0%} {np.median(rre):7.2f}° {np.median(rte):7.3f}m {np.median(times) * 1e3:7.0f}ms")
