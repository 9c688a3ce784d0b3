"""Worker of ``test_distributed.py``: two CPU ranks (gloo) train the toy MT-PCR for two steps.

Run as ``python -m torch.distributed.run --nproc_per_node=2 tests/training/ddp_worker.py OUT_DIR``; each rank
writes its weights before and after training to ``OUT_DIR/rank<r>_{initial,final}.npy`` and the names of the
pairs it trained to ``OUT_DIR/rank<r>_pairs.txt``. The ranks start from *different* initialisations (seed
100 + rank): DDP must broadcast rank 0's and keep them in step. The second pair is cut to 350 points a cloud
(the first keeps the toy network's 400), so the size-balanced split gives the first to rank 0 every epoch.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path


def main(out: Path) -> None:
    import numpy as np
    import torch
    import torch.distributed as dist

    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from pcreg.data import RegistrationPair
    from pcreg.training import Trainer, TrainingRecipe, init_distributed
    from tests.training._toy import flat_weights, network_pairs, toy_model

    torch.set_num_threads(1)
    rank, world = init_distributed("gloo")
    assert world == 2, world
    model = toy_model(100 + rank)
    np.save(out / f"rank{rank}_initial.npy", flat_weights(model))
    recipe = TrainingRecipe(epochs=2, pretrain_epochs=1, lr=1e-3, loss="cpu-small", overlap_threshold=0.2)
    trainer = Trainer(model, recipe, checkpoint_dir=out / "run", verbose=0,
                      random_state=0, max_time=1e6)  # max_time: the ranks agree on time every step
    pairs = network_pairs(2)
    rng = np.random.default_rng(0)
    small = pairs[1]
    pairs[1] = RegistrationPair(small.source[rng.choice(len(small.source), 350, replace=False)],
                                small.target[rng.choice(len(small.target), 350, replace=False)],
                                small.T_target_source, name=small.name)
    trained = []
    prepare = trainer._prepare

    def logged(pair, seed):
        trained.append(pair.name)
        return prepare(pair, seed)

    trainer._prepare = logged
    history = trainer.fit(pairs)
    np.save(out / f"rank{rank}_final.npy", flat_weights(model))
    (out / f"rank{rank}_pairs.txt").write_text(" ".join(trained) + "\n")
    (out / "names.txt").write_text(f"{pairs[0].name} {pairs[1].name}\n")
    (out / f"rank{rank}_steps.txt").write_text(f"{trainer.state.global_step} {len(history)}\n")
    dist.barrier()
    dist.destroy_process_group()


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main(Path(sys.argv[1]))
