"""How a model is trained: :class:`TrainSettings`, the training hyper-parameters spelled once
(what :class:`~vcm.models.config.ModelConfig` is to the architecture). No torch."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

__all__ = ["CORRECTION_TARGETS", "DEFAULT_LR", "PAPER_LR", "VAL_SPLITS", "TrainSettings"]

#: What the correction is trained against (see :mod:`vcm.models.out_of_fold`, which is numpy).
CORRECTION_TARGETS = ("in_sample", "out_of_fold")

#: Validation-frame choices (see :class:`~vcm.models.training.Trainer`).
VAL_SPLITS = ("block", "random")
#: What may ship (:attr:`TrainSettings.start`).
STARTS = ("auto", "linear")
DEFAULT_LR = 1e-3
PAPER_LR = 1e-4


@dataclass(frozen=True)
class TrainSettings:
    """How a model is trained (what :class:`ModelConfig` is to the architecture): the one place
    the training hyper-parameters are spelled. :func:`train` and :class:`Trainer` take one, and
    keyword overrides of its fields (``train(..., epochs=3)``).

    Attributes:
        val_fraction: share of the frames held out for validation (decides the kept weights).
        val_split: ``"block"`` (the last frames, default) or ``"random"`` (see :class:`Trainer`).
        epochs: stop after this many epochs (``None``: time budget / plateau).
        time_budget: stop after this many seconds of training (``None`` with ``epochs`` also
            ``None``: :data:`vcm.models.training.DEFAULT_TIME_BUDGET`).
        lr: peak learning rate (``None``: from the schedule).
        schedule: ``"cosine"`` (default), ``"paper"`` or ``"constant"``.
        batch_size: frames per step.
        laplacian_weight: weight of the L1 Laplacian loss (0 = point loss only).
        mixup: share of each batch replaced by blends of two training frames.
        seed: seeds the split, the init and the batch order.
        device: torch device; ``None`` uses CUDA when torch sees one.
        float16: store the exported weights as float16.
        patience: plateau patience in epochs (checked in the second half of the run).
        min_delta: relative validation improvement that resets the patience.
        correction_target: what the gated correction of the linear path is trained against:
            ``"in_sample"`` (default: the training frames, which the start nearly reproduces)
            or ``"out_of_fold"`` (each training frame coded by a start fitted without its
            fold: the residual the start leaves on unseen frames; :mod:`vcm.models.out_of_fold`).
        folds: contiguous folds of the training frames for ``"out_of_fold"``.
        start: ``"auto"`` (default): where the linear path is in use and the validation split is
            a block, a piecewise-rigid model (:func:`vcm.models.piecewise_rigid.choose_start`)
            ships instead of the network when it extrapolates better at the same latent
            values; ``"linear"``: always the network (its linear start).
        open_gate: start the decoder gate at 1 with the last decoder layer at 0 (the model
            still starts at the linear path; the last layer learns from the first step).
    """

    val_fraction: float = 0.1
    val_split: str = "block"
    epochs: int | None = None
    time_budget: float | None = None
    lr: float | None = None
    schedule: str = "cosine"
    batch_size: int = 16
    laplacian_weight: float = 0.0
    mixup: float = 0.5
    seed: int = 0
    device: str | None = None
    float16: bool = False
    patience: int = 30
    min_delta: float = 0.005
    correction_target: str = "in_sample"
    folds: int = 5
    open_gate: bool = False
    start: str = "auto"

    def __post_init__(self) -> None:
        if self.val_split not in VAL_SPLITS:
            raise ValueError(f"val_split must be one of {VAL_SPLITS}, got {self.val_split!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.correction_target not in CORRECTION_TARGETS:
            raise ValueError(f"correction_target must be one of {CORRECTION_TARGETS}, "
                             f"got {self.correction_target!r}")
        if self.start not in STARTS:
            raise ValueError(f"start must be one of {STARTS}, got {self.start!r}")
        if self.folds < 2:
            raise ValueError(f"folds must be >= 2, got {self.folds}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")

    def with_overrides(self, **overrides: Any) -> TrainSettings:
        """A copy with some fields replaced (``TypeError`` naming an unknown one)."""
        unknown = sorted(set(overrides) - {f.name for f in fields(self)})
        if unknown:
            raise TypeError(f"unknown training setting(s): {', '.join(unknown)}")
        return replace(self, **overrides) if overrides else self

    def peak_lr(self) -> float:
        """The learning rate the schedule peaks at (``lr`` or the schedule's default)."""
        return float(self.lr if self.lr is not None else (PAPER_LR if self.schedule == "paper" else DEFAULT_LR))
