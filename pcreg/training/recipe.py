"""The training recipe of MT-PCR: schedule, loss and augmentation, apart from the network's configuration.

A :class:`TrainingRecipe` is an immutable section (:class:`pcreg.config.ConfigSection`): nested
``set_params(recipe__lr=...)`` on :class:`~pcreg.registration.MTPCRRegistrator`, ``replace``,
``to_dict``/``from_dict``. Presets (:data:`RECIPES`) follow the authors' training scripts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from ..config import ConfigSection
from ..validation import check_option, check_scalar

__all__ = ["TrainingRecipe", "RECIPES", "AUGMENTATIONS"]

AUGMENTATIONS = (None, "3dmatch", "kitti", "geotransformer_3dmatch")
"""Values of :attr:`TrainingRecipe.augmentation`: None or a key of :data:`pcreg.data.AUGMENTATION_PRESETS`."""


@dataclass(frozen=True)
class TrainingRecipe(ConfigSection):
    """How MT-PCR is trained (CAST's recipe: AdamW, StepLR, clipping, teacher-forced first epochs).

    Attributes:
        epochs: training epochs (the authors: 6 on 3DMatch, 40 on KITTI).
        lr: AdamW learning rate (1e-4).
        weight_decay: AdamW weight decay (1e-4).
        lr_step: StepLR step size, in scheduler steps (5).
        lr_gamma: StepLR decay factor (0.9).
        lr_step_iterations: the scheduler also steps every this many iterations of an epoch (the authors'
            3DMatch trainer: 5000, with a step at each epoch's end too); None: once per epoch only.
        grad_clip: gradient-norm clip (0.5).
        pretrain_epochs: first epochs with teacher-forced coarse matching and no pose loss (CAST's
            ``pretrain_feat_epochs``: 1 on 3DMatch, 10 on KITTI).
        overlap_threshold: node overlap above which a coarse pair is allowed while teacher forcing (0.1 / 0.2).
        loss: a key of :data:`pcreg.losses.LOSS_PRESETS` (the overlap-head term follows the network's
            ``coarse.use_overlap_head``).
        augmentation: joint augmentation of the training pairs: None or a key of
            :data:`pcreg.data.AUGMENTATION_PRESETS`.
        max_steps_per_epoch: use at most this many pairs per epoch (None: all).

    Examples:
        >>> TrainingRecipe.preset("3dmatch").epochs, TrainingRecipe.preset("kitti").epochs
        (6, 40)
        >>> TrainingRecipe.preset("3dmatch", lr=5e-5).lr
        5e-05
    """

    epochs: int = 10
    lr: float = 1e-4
    weight_decay: float = 1e-4
    lr_step: int = 5
    lr_gamma: float = 0.9
    lr_step_iterations: int | None = None
    grad_clip: float = 0.5
    pretrain_epochs: int = 1
    overlap_threshold: float = 0.1
    loss: str = "3dmatch"
    augmentation: str | None = None
    max_steps_per_epoch: int | None = None

    #: fields that may change when a run resumes
    RESUMABLE_FIELDS: ClassVar[tuple[str, ...]] = ("epochs",)

    def validate(self) -> None:
        from ..losses import LOSS_PRESETS

        check_scalar(self.epochs, "TrainingRecipe.epochs", kind=int, min=0)
        check_scalar(self.lr, "TrainingRecipe.lr", min=0.0, include_min=False)
        check_scalar(self.weight_decay, "TrainingRecipe.weight_decay", min=0.0)
        check_scalar(self.lr_step, "TrainingRecipe.lr_step", kind=int, min=1)
        check_scalar(self.lr_gamma, "TrainingRecipe.lr_gamma", min=0.0, include_min=False, max=1.0)
        check_scalar(self.lr_step_iterations, "TrainingRecipe.lr_step_iterations", kind=int, min=1, allow_none=True)
        check_scalar(self.grad_clip, "TrainingRecipe.grad_clip", min=0.0, include_min=False)
        check_scalar(self.pretrain_epochs, "TrainingRecipe.pretrain_epochs", kind=int, min=0)
        check_scalar(self.overlap_threshold, "TrainingRecipe.overlap_threshold", min=0.0, max=1.0)
        check_option(self.loss, "TrainingRecipe.loss", tuple(LOSS_PRESETS))
        check_option(self.augmentation, "TrainingRecipe.augmentation", AUGMENTATIONS)
        check_scalar(self.max_steps_per_epoch, "TrainingRecipe.max_steps_per_epoch", kind=int, min=1,
                     allow_none=True)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> TrainingRecipe:
        """The recipe named ``name`` (a key of :data:`RECIPES`) with ``overrides``.

        Raises:
            ValueError: an unknown name, listing the known ones.
        """
        if not isinstance(name, str) or name not in RECIPES:
            raise ValueError(f"unknown training recipe {name!r}; choose one of {sorted(RECIPES)}")
        return RECIPES[name].replace(**overrides)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainingRecipe:
        """Rebuild from :meth:`to_dict` output; a ``"preset"`` key names the base recipe."""
        if isinstance(d, dict) and "preset" in d:
            d = dict(d)
            return cls.preset(d.pop("preset"), **d)
        return super().from_dict(d)

    def resume_fields(self) -> dict[str, Any]:
        """:meth:`to_dict` without :attr:`RESUMABLE_FIELDS`: what must match for a run to resume."""
        d = self.to_dict()
        for name in self.RESUMABLE_FIELDS:
            d.pop(name)
        return d


_3DMATCH = TrainingRecipe(epochs=6, lr_step_iterations=5000, pretrain_epochs=1, overlap_threshold=0.1,
                          loss="3dmatch", augmentation="3dmatch")
_KITTI = TrainingRecipe(epochs=40, pretrain_epochs=10, overlap_threshold=0.2, loss="kitti", augmentation="kitti")

RECIPES: dict[str, TrainingRecipe] = {
    "3dmatch": _3DMATCH,
    "kitti": _KITTI,
    "cast-3dmatch": _3DMATCH,
    "cast-kitti": _KITTI,
    "pcreg-3dmatch": TrainingRecipe(loss="3dmatch", overlap_threshold=0.1),
    "pcreg-kitti": TrainingRecipe(pretrain_epochs=10, overlap_threshold=0.2, loss="kitti"),
    "cpu-small": TrainingRecipe(overlap_threshold=0.2, loss="cpu-small"),
}
"""Training recipes by name, one per :data:`pcreg.models.PRESETS` entry.

``"3dmatch"`` / ``"kitti"`` (and CAST's, the same trainer): the authors' schedule (AdamW 1e-4, StepLR(5, 0.9)
stepped at each epoch's end and, on 3DMatch, every 5000 iterations; 6 / 40 epochs; their augmentation).
``"pcreg-*"`` and ``"cpu-small"``: pcreg's default schedule (10 epochs, one scheduler step per epoch, no
augmentation).
"""
