"""Where does the shipped ``cpu-small`` MT-PCR lose pairs? Per-term gradient norms and matching statistics.

On ``--pairs`` training pairs of ``scripts/train_shipped_model.py`` (the same data and scaling), with the weights
of ``--weights`` (a Registrator folder, default the shipped one) or ``--checkpoint`` (a training checkpoint):

- **gradient norm per loss term**: the L2 norm over all parameters of the gradient of ``weight * term`` (the
  weights of the ``cpu-small`` loss preset, pose included): a term whose norm dwarfs the others sets the
  direction of every clipped step;
- **PIR**: coarse node correspondences whose source node, moved by the ground truth, lies within two
  keypoint-node radii of its target node;
- **positive rows / arg-max hits**: kept keypoints with a candidate within the positive radius, and among them
  the share whose arg-max matching logit is that positive (chance: 1 / candidates);
- **virtual error**: median ground-truth distance from an anchor to its virtual correspondence (model units).

    .venv/bin/python scripts/diagnose_shipped_model.py --pairs 8
    .venv/bin/python scripts/diagnose_shipped_model.py --checkpoint runs/cpu-small/last.pt
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from _common import set_threads  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=6, help="training pairs to look at (spread over the epoch)")
    ap.add_argument("--weights", type=Path, default=None, help="Registrator folder (default: the shipped one)")
    ap.add_argument("--checkpoint", type=Path, default=None, help="a training checkpoint (last.pt) instead")
    ap.add_argument("--threads", type=int, default=1, help="torch and numba threads (default 1)")
    args = ap.parse_args(argv)
    if args.pairs < 1:
        ap.error("--pairs must be >= 1")

    import torch

    set_threads(args.threads)
    from train_shipped_model import training_data

    from pcreg.losses import LOSS_TERMS, MTPCRLoss
    from pcreg.losses.labels import candidate_labels
    from pcreg.metrics import patch_inlier_ratio
    from pcreg.registration import MTPCRRegistrator, load
    from pcreg.training import load_checkpoint

    warnings.simplefilter("ignore")
    reg = load(args.weights) if args.weights is not None else MTPCRRegistrator.from_pretrained("cpu-small", verbose=0)
    model = reg.model_
    if args.checkpoint is not None:
        model.load_state_dict(load_checkpoint(args.checkpoint)["model"])
    model.train()
    loss = MTPCRLoss(reg._training_recipe().loss)
    cfg = loss.config
    weight = cfg.term_weights()
    train, _ = training_data(384, 384, 60.0)
    pairs = reg._training_pairs(train, augment=False)
    params = [p for p in model.parameters() if p.requires_grad]
    norms = {name: [] for name in LOSS_TERMS}
    stats = []
    for i in np.linspace(0, len(pairs) - 1, args.pairs).astype(int):
        pair = pairs[int(i)]
        out = model(model.preprocess(pair.source, pair.target, random_state=int(i)))
        terms = loss(out, pair.T_target_source, pose=True)
        for name in LOSS_TERMS:
            model.zero_grad()
            if terms[name].requires_grad:
                (weight[name] * terms[name]).backward(retain_graph=True)
            sq = sum(float((p.grad.double() ** 2).sum()) for p in params if p.grad is not None)
            norms[name].append(sq ** 0.5)
        with torch.no_grad():
            T = torch.as_tensor(pair.T_target_source, dtype=out.target_nodes.dtype)
            move = lambda x: x @ T[:3, :3].T + T[:3, 3]  # noqa: E731
            corr = out.coarse_correspondences
            pir = patch_inlier_ratio(out.source_nodes[corr[:, 1]].double().numpy(),
                                     out.target_nodes[corr[:, 0]].double().numpy(), pair.T_target_source,
                                     radius=2 * model.config.keypoints.node_radius)
            lab = candidate_labels(out.candidate_points, out.candidate_mask, out.anchor_points, T,
                                   cfg.positive_radius, cfg.negative_radius)
            rows = lab.row_mask
            hits = (out.matching_logits.argmax(1) == lab.positive_index)[rows].float()
            virtual = (move(out.virtual_points) - out.anchor_points).norm(dim=1)
        stats.append((pir, float(rows.float().mean()) if len(rows) else 0.0,
                      float(hits.mean()) if len(hits) else float("nan"),
                      float(virtual.median()) if len(virtual) else float("nan"), out.candidate_mask.shape[1]))
        print(f"pair {int(i):4d}: " + "  ".join(f"{n} {norms[n][-1]:.2f}" for n in LOSS_TERMS)
              + f"  | PIR {pir:.2f}", flush=True)
    s = np.array(stats, dtype=float)
    print("\nmedian gradient norm per weighted term: "
          + ", ".join(f"{n} {np.median(norms[n]):.2f}" for n in LOSS_TERMS))
    print(f"PIR {np.nanmean(s[:, 0]):.2f}; keypoint rows with a positive {np.nanmean(s[:, 1]):.2f}; arg-max hits "
          f"{np.nanmean(s[:, 2]):.2f} (chance {1 / s[0, 4]:.2f}); median virtual error {np.nanmedian(s[:, 3]):.2f} "
          f"model units (voxel {model.config.voxel_size:g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
