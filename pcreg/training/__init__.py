"""Training MT-PCR: the loop behind :meth:`pcreg.registration.MTPCRRegistrator.fit`.

- :class:`~pcreg.training.recipe.TrainingRecipe`: the schedule, loss and augmentation (presets in
  :data:`~pcreg.training.recipe.RECIPES`, one per network preset).
- :class:`~pcreg.training.loop.Trainer`: AdamW + StepLR, gradient clipping, teacher-forced first epochs,
  progress bars, validation recall, atomic checkpoints, exact resume, DistributedDataParallel under torchrun
  (:func:`~pcreg.training.loop.rank_split`: the pairs of each distributed step, grouped by size).
- :func:`~pcreg.training.checkpoint.save_checkpoint` / :func:`~pcreg.training.checkpoint.load_checkpoint`:
  atomic, pickle-free checkpoint files.
- :func:`~pcreg.training.distributed.init_distributed`: start the process group torchrun describes.

Importing this package imports torch.
"""

from .checkpoint import load_checkpoint, save_checkpoint
from .distributed import init_distributed
from .loop import CHECKPOINT_NAME, VALIDATION_RTE_VOXELS, Trainer, TrainingState, as_recipe, rank_split
from .recipe import AUGMENTATIONS, RECIPES, TrainingRecipe

__all__ = ["Trainer", "TrainingState", "TrainingRecipe", "RECIPES", "AUGMENTATIONS", "as_recipe", "CHECKPOINT_NAME",
           "VALIDATION_RTE_VOXELS", "save_checkpoint", "load_checkpoint", "init_distributed", "rank_split"]
