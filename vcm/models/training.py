"""Training: normalisation, split, Adam with an L1 point loss, schedules, early stopping,
checkpoints, and the finished :class:`~vcm.models.bundle.ModelBundle`.

Normalisation (decides quality; see docs/models.md and :mod:`vcm.models.normalisation`): each
frame's centroid and best-fit rotation are removed, the Procrustes-mean training shape (the
*template*) is subtracted and the offsets are divided by one global scale (their RMS). The
network therefore only models non-rigid deformation around the mean shape; centroid and rotation
travel in the latent's global row, so decoding needs nothing else.
"""

from __future__ import annotations

import copy
import hashlib
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from vcm.errors import InputError, TopologyMismatchError
from vcm.formats.atomic import atomic_write
from vcm.formats.topology import Topology
from vcm.models import checkpoint as ckpt
from vcm.models.autoencoder import MeshAutoencoder
from vcm.models.bundle import ModelBundle
from vcm.models.config import ModelConfig, auto_basis_size, choose_levels
from vcm.models.graph_sampling import (
    Hierarchy,
    build_hierarchy,
    latent_regions,
    restrict_to_regions,
    seam_reach,
)
from vcm.models.linear_start import choose_normalisation
from vcm.models.normalisation import GLOBAL_VALUES, Normalisation
from vcm.models.out_of_fold import out_of_fold_reconstruction
from vcm.models.piecewise_rigid import choose_start
from vcm.models.prigid_bundle import PiecewiseRigidBundle
from vcm.models.settings import DEFAULT_LR, PAPER_LR, VAL_SPLITS, TrainSettings

__all__ = ["DEFAULT_LR", "PAPER_LR", "VAL_SPLITS", "Trainer", "TrainSettings", "train"]

#: Wall-clock budget when neither ``epochs`` nor ``time_budget`` is given (seconds).
DEFAULT_TIME_BUDGET = 480.0
#: Epoch cap when only a time budget is given.
MAX_EPOCHS = 5000
#: Mixup blend weights are drawn from [-e, 1 + e]: a little linear extrapolation beyond the
#: segment between two training poses, as unseen poses are not all inside it.
MIXUP_EXTRAPOLATION = 0.25
#: The correction is kept only where it lowers the validation error by this share of the start's.
CORRECTION_MARGIN = 0.05


# --------------------------------------------------------------------------- helpers
def _tensor_to_numpy(obj: Any) -> np.ndarray | None:
    """Checkpoint hook: a tensor's CPU array (``None`` for anything else)."""
    return obj.detach().cpu().numpy() if isinstance(obj, torch.Tensor) else None


def build_model_hierarchy(topology: Topology, config: ModelConfig,
                          rest: np.ndarray | None = None) -> Hierarchy:
    """The sampling hierarchy for ``config`` (block count derived from the mesh if unset), with
    the decoder's up tables kept inside latent regions when ``config`` asks for it."""
    edges = topology.edges()
    kw = dict(stride=config.stride, radius=config.radius, keep=config.keep(),
              connect_components=config.connect_components, positions=rest, seed=config.seed)
    if config.n_blocks is not None:
        h = build_hierarchy(topology.n_vertices, edges, config.n_blocks, **kw)
    else:
        h = build_hierarchy(topology.n_vertices, edges, None,
                            target_latent=config.target_latent_vertices + 1, **kw)
        h = h.prefix(choose_levels(h.vertex_counts, config.target_latent_vertices))
    if config.seam_levels is None or (config.seam_levels == "auto" and not config.keep()):
        return h
    owner, _, radius = latent_regions(topology.n_vertices, h.levels[0].fine_edges,
                                      h.latent_vertices)
    seam = config.resolved_seam_levels(lambda k: seam_reach(h, k), float(radius.mean()))
    if seam is None or seam >= h.n_levels:
        return h
    return restrict_to_regions(h, owner, seam)



def build_model(hierarchy: Hierarchy, config: ModelConfig,
                positions: np.ndarray | None = None) -> MeshAutoencoder:
    """The autoencoder for a hierarchy (seed torch's generator first for a reproducible init).

    ``positions [V, 3]`` (the training template) decide which neighbours ``max_neighbors``
    keeps; without them the first ones in table order are kept."""
    m = (auto_basis_size(hierarchy.levels[0].down_mask) if config.basis_size == "auto"
         else int(config.basis_size))
    return MeshAutoencoder(hierarchy, config.block_channels(hierarchy.n_levels), m,
                           max_neighbors=config.max_neighbors, positions=positions,
                           neighbor_order=config.neighbor_order, residual=config.residual,
                           linear_path=config.uses_linear_path())


def bbox_diagonal(positions: np.ndarray) -> float:
    """Mean over frames of the per-frame bounding-box diagonal (the %-error denominator)."""
    p = np.asarray(positions)
    return float(np.linalg.norm(p.max(1).astype(np.float64) - p.min(1), axis=1).mean())


def laplacian(x: torch.Tensor, edges: torch.Tensor, degree: torch.Tensor) -> torch.Tensor:
    """Uniform graph Laplacian ``x_i - mean_j x_j`` of ``x [B, V, 3]`` over undirected edges."""
    acc = torch.zeros_like(x)
    acc.index_add_(1, edges[:, 0], x.index_select(1, edges[:, 1]))
    acc.index_add_(1, edges[:, 1], x.index_select(1, edges[:, 0]))
    return x - acc / degree[None, :, None]


def schedule_lr(schedule: str, lr: float, progress: float, epoch: int) -> float:
    """Learning rate at ``progress`` (0..1 of the run) / ``epoch``.

    ``"cosine"``: 3 % linear warm-up, then cosine decay to 1 % of ``lr`` at the end of the run
    (the end is the epoch count or the time budget, whichever comes first).
    ``"paper"``: ``lr * 0.9 ** epoch`` (Zhou et al.: 1e-4, x0.9 per epoch).
    ``"constant"``: ``lr``.
    """
    if schedule == "paper":
        return lr * 0.9 ** epoch
    if schedule == "constant":
        return lr
    if schedule != "cosine":
        raise ValueError(f"unknown schedule {schedule!r}")
    p = min(max(progress, 0.0), 1.0)
    warm = 0.03
    if p < warm:
        return lr * (0.1 + 0.9 * p / warm)
    q = (p - warm) / (1 - warm)
    return lr * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * q)))


@dataclass
class History:
    """Per-epoch log: ``(epoch, seconds, lr, train_loss, val_error)``; val in data units."""

    rows: list[tuple[int, float, float, float, float]] = field(default_factory=list)


# --------------------------------------------------------------------------- trainer
class Trainer:
    """Lower-level training driver; :func:`train` wraps it.

    Args:
        positions: ``[T, V, 3]`` frames (all of them; ``settings.val_fraction`` of them is held
            out for validation and decides which weights are kept).
        topology: the mesh.
        config: architecture (defaults: :class:`ModelConfig`).
        settings: the training hyper-parameters (:class:`TrainSettings`); keyword ``overrides``
            replace single fields. ``val_split="block"`` (default) holds out the last frames,
            one contiguous block, so the kept weights are those that extrapolate to poses not
            seen in training (the paper held out whole sequences); ``"random"`` a seeded random
            subset (rewards interpolation, the behaviour before 2026-12-15). ``mixup`` replaces
            that share of each batch by blends ``l x_i + (1-l) x_j`` of two training frames
            (``l`` uniform in -0.25..1.25) in aligned space: unseen poses mostly lie in the span
            of the training poses.
        latent_names: optional names of latent vertices, ``{mesh vertex: name}`` (e.g. from a
            landmarks file); stored in the bundle so edits can say ``--take head``.
        log: called with one-line status messages.
    """

    def __init__(self, positions: np.ndarray, topology: Topology,
                 config: ModelConfig | None = None, settings: TrainSettings | None = None, *,
                 latent_names: Mapping[int, str] | None = None,
                 log: Callable[[str], None] | None = None, **overrides: Any) -> None:
        positions = np.asarray(positions)
        if positions.ndim != 3 or positions.shape[2] != 3:
            raise InputError(f"positions must be [T, V, 3], got {tuple(positions.shape)}")
        if positions.shape[1] != topology.n_vertices:
            raise TopologyMismatchError(
                f"positions have {positions.shape[1]} vertices, the topology has "
                f"{topology.n_vertices}")
        if positions.shape[0] < 1:
            raise InputError("no frames to train on")
        if not np.isfinite(positions).all():
            raise InputError("positions contain NaN or Inf")
        self.config = config or ModelConfig()
        #: The config as given ("auto" fields unresolved): what the bundle records.
        self.requested_config = self.config
        need = GLOBAL_VALUES.get(self.config.normalisation, GLOBAL_VALUES["none"])
        if self.config.latent_channels < need:
            raise ValueError(f"normalisation {self.config.normalisation!r} needs "
                             f"latent_channels >= {need} (the global row)")
        st = (settings or TrainSettings()).with_overrides(**overrides)
        self.settings = st
        self.topology = topology
        self.positions = np.ascontiguousarray(positions, np.float32)
        # Flat copies of the settings the loop and the checkpoint read.
        self.seed = int(st.seed)
        self.schedule = st.schedule
        self.lr = st.peak_lr()
        self.batch_size = int(st.batch_size)
        self.laplacian_weight = float(st.laplacian_weight)
        self.mixup = float(st.mixup)
        self.val_split = st.val_split
        self.latent_names = {int(k): str(v) for k, v in (latent_names or {}).items()}
        self.log = log or (lambda msg: None)
        self.device = torch.device(st.device if st.device is not None
                                   else ("cuda" if torch.cuda.is_available() else "cpu"))

        t = self.positions.shape[0]
        rng = np.random.default_rng(self.seed)
        n_val = int(round(st.val_fraction * t)) if t > 1 else 0
        n_val = min(max(n_val, 1 if st.val_fraction > 0 and t > 1 else 0), t - 1)
        perm = rng.permutation(t)
        if st.val_split == "block":
            perm = np.arange(t)[::-1]
        self.val_idx = np.sort(perm[:n_val])
        self.train_idx = np.sort(perm[n_val:])
        self.diag = bbox_diagonal(self.positions)

        rest = self.positions[self.train_idx[0]]
        self.hierarchy = build_model_hierarchy(topology, self.config, rest)
        #: Validation error of each candidate linear start (``normalisation="auto"``).
        self.linear_start_errors: dict[str, float] = {}
        if self.config.normalisation == "auto":
            scheme = "rigid"
            if self.config.uses_linear_path():
                k = self.hierarchy.vertex_counts[-1] * self.config.latent_channels
                scheme, self.linear_start_errors = choose_normalisation(
                    self.positions, self.train_idx, self.val_idx, k, self.config.latent_channels)
            self.config = replace(self.config, normalisation=scheme)
            if self.linear_start_errors:
                self.log("linear start: " + ", ".join(
                    f"{s} {self.percent(e):.3f}%" for s, e in self.linear_start_errors.items())
                    + f" on the validation frames; {scheme} kept")
        self.norm = Normalisation.fit(self.positions[self.train_idx], self.config.normalisation)
        torch.manual_seed(self.seed)
        self.model = build_model(self.hierarchy, self.config,
                                 self.norm.template).to(self.device)
        x, _ = self.norm.forward(self.positions, self.config.latent_channels)
        if self.config.uses_linear_path():  # a resumed checkpoint overwrites it with its own state
            # Fitted on the training frames only: the validation block then measures how the
            # start extrapolates, so an epoch of correction is kept only where it extrapolates
            # better (a PCA that saw the validation frames nearly interpolates them, and before
            # 2026-12-16 no correction could beat it there: "best epoch 0" everywhere).
            # Trainer.bundle refits it on every frame when the correction is not kept.
            self.model.set_linear_path(x[self.train_idx])
            if st.open_gate:
                self.model.open_decoder_gate()
        self.correction_target = st.correction_target
        #: What the linear path projects in training (``None``: the frames themselves): the
        #: out-of-fold reconstructions, so the decoder sees the codes the start gives new poses.
        self._lin_in: torch.Tensor | None = None
        if self.config.uses_linear_path() and st.correction_target == "out_of_fold":
            oof = x.copy()
            oof[self.train_idx] = out_of_fold_reconstruction(
                x[self.train_idx], int(self.model.lin_basis.shape[0]), st.folds)
            self._lin_in = torch.from_numpy(oof).to(self.device)
        self._x_numpy = x
        self.opt = torch.optim.Adam(self.model.parameters(), lr=self.lr)
        self.x = torch.from_numpy(x).to(self.device)
        if self.laplacian_weight > 0:
            e = torch.from_numpy(topology.edges()).to(self.device)
            deg = torch.zeros(topology.n_vertices, device=self.device)
            deg.index_add_(0, e.reshape(-1), torch.ones(e.numel(), device=self.device))
            self._lap = (e, deg.clamp_min(1))
        self.epoch = 0
        self.step = 0
        self.elapsed = 0.0
        self.best_val = math.inf
        self.best_epoch = -1
        self.best_state: dict[str, torch.Tensor] | None = None
        self.initial_val = math.nan
        self.history = History()
        self._gen = torch.Generator().manual_seed(self.seed + 1)

    # ------------------------------------------------------------------ evaluation
    @torch.no_grad()
    def evaluate(self, idx: np.ndarray | None = None, model: MeshAutoencoder | None = None
                 ) -> float:
        """Mean per-vertex Euclidean error in data units on frames ``idx`` (default: val)."""
        idx = self.val_idx if idx is None else idx
        if len(idx) == 0:
            idx = self.train_idx
        model = model or self.model
        model.eval()
        total = 0.0
        for s in range(0, len(idx), 32):
            xb = self.x[torch.as_tensor(idx[s:s + 32], device=self.device)]
            d = torch.linalg.vector_norm(model(xb) - xb, dim=2)
            total += float(d.sum())
        model.train()
        return total / (len(idx) * self.topology.n_vertices) * self.norm.scale

    def percent(self, err: float) -> float:
        """An error in data units as % of the bbox diagonal."""
        return 100.0 * err / self.diag if self.diag > 0 else math.nan

    # ------------------------------------------------------------------ training
    def _loss(self, xb: torch.Tensor, lin_in: torch.Tensor | None = None) -> torch.Tensor:
        pred = self.model(xb) if lin_in is None else self.model.decode(self.model.encode(xb, lin_in))
        loss = (pred - xb).abs().mean()
        if self.laplacian_weight > 0:
            e, deg = self._lap
            loss = loss + self.laplacian_weight * (
                laplacian(pred, e, deg) - laplacian(xb, e, deg)).abs().mean()
        return loss

    def _augment(self, xb: torch.Tensor, lin_in: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Mixup of a batch (and of its out-of-fold inputs, with the same blends)."""
        if self.mixup <= 0:
            return xb, lin_in
        n = xb.shape[0]
        g = self._gen
        pick = torch.rand(n, generator=g) < self.mixup
        partner = torch.from_numpy(self.train_idx)[torch.randint(len(self.train_idx), (n,),
                                                                 generator=g)]
        lo, hi = -MIXUP_EXTRAPOLATION, 1 + MIXUP_EXTRAPOLATION
        lam = (lo + (hi - lo) * torch.rand(n, generator=g)).to(xb)[:, None, None]
        partner = partner.to(self.device)
        pick = pick.to(self.device)[:, None, None]
        mixed = torch.where(pick, lam * xb + (1 - lam) * self.x[partner], xb)
        if lin_in is not None:
            lin_in = torch.where(pick, lam * lin_in + (1 - lam) * self._lin_in[partner], lin_in)
        return mixed, lin_in

    def fit(self, epochs: int | None = None, time_budget: float | None = None, *,
            progress: bool = True, checkpoint: str | os.PathLike[str] | None = None,
            patience: int | None = None, min_delta: float | None = None,
            callback: Callable[[Trainer], bool | None] | None = None) -> None:
        """Train until ``epochs``, the ``time_budget`` (seconds, training time including time
        before a resume), or a validation plateau (no relative improvement of ``min_delta`` for
        ``patience`` epochs, checked in the second half of the run), whichever comes first.
        ``callback(trainer)`` runs after every epoch (after the checkpoint); returning True stops
        training there (an interruption: the schedule still assumes the full run)."""
        patience = self.settings.patience if patience is None else patience
        min_delta = self.settings.min_delta if min_delta is None else min_delta
        if epochs is None and time_budget is None:
            time_budget = DEFAULT_TIME_BUDGET
        max_epochs = epochs if epochs is not None else MAX_EPOCHS
        if math.isnan(self.initial_val):
            self.initial_val = self.evaluate()
            if self.config.uses_linear_path() and self.best_state is None:
                # The starting point (the PCA path alone) is a candidate like any epoch, so
                # the kept weights are never worse than PCA on the validation frames.
                self.best_val, self.best_epoch = self.initial_val, 0
                self.best_state = copy.deepcopy(self.model.state_dict())
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=max_epochs if epochs is not None else int(time_budget),
                       initial=self.epoch if epochs is not None else int(self.elapsed),
                       unit="ep" if epochs is not None else "s", dynamic_ncols=True,
                       desc="train")
        n_train = len(self.train_idx)
        steps_per_epoch = max(1, math.ceil(n_train / self.batch_size))
        since_best = 0
        start = time.perf_counter() - self.elapsed
        try:
            while self.epoch < max_epochs:
                self.model.train()
                order = torch.randperm(n_train, generator=self._gen).numpy()
                run_loss = 0.0
                for b in range(steps_per_epoch):
                    prog = max(
                        (self.epoch + b / steps_per_epoch) / epochs if epochs else 0.0,
                        (time.perf_counter() - start) / time_budget if time_budget else 0.0)
                    lr = schedule_lr(self.schedule, self.lr, prog, self.epoch)
                    for grp in self.opt.param_groups:
                        grp["lr"] = lr
                    sel = self.train_idx[order[b * self.batch_size:(b + 1) * self.batch_size]]
                    sel_t = torch.as_tensor(sel, device=self.device)
                    xb, lin_in = self._augment(
                        self.x[sel_t], None if self._lin_in is None else self._lin_in[sel_t])
                    loss = self._loss(xb, lin_in)
                    self.opt.zero_grad(set_to_none=True)
                    loss.backward()
                    self.opt.step()
                    self.step += 1
                    run_loss += float(loss.detach())
                self.epoch += 1
                self.elapsed = time.perf_counter() - start
                val = self.evaluate()
                train_l1 = run_loss / steps_per_epoch * self.norm.scale
                self.history.rows.append((self.epoch, self.elapsed, lr, train_l1, val))
                if val < self.best_val * (1 - min_delta):
                    since_best = 0
                else:
                    since_best += 1
                if val < self.best_val:
                    self.best_val, self.best_epoch = val, self.epoch
                    self.best_state = copy.deepcopy(self.model.state_dict())
                if bar is not None:
                    bar.set_postfix_str(
                        f"loss {train_l1:.4g} val {val:.4g} ({self.percent(val):.3f}%) "
                        f"best {self.percent(self.best_val):.3f}%", refresh=False)
                    if epochs is not None:
                        bar.update(1)
                    else:
                        bar.update(min(int(self.elapsed), int(time_budget)) - bar.n)
                if checkpoint is not None:
                    self.save_checkpoint(checkpoint)
                done = time_budget is not None and self.elapsed >= time_budget
                prog = max(self.epoch / epochs if epochs else 0.0,
                           self.elapsed / time_budget if time_budget else 0.0)
                if done:
                    break
                if callback is not None and callback(self):
                    break
                if prog >= 0.5 and since_best >= patience:
                    self.log(f"validation plateau after {self.epoch} epochs")
                    break
        finally:
            if bar is not None:
                bar.close()
        self.log(f"trained {self.epoch} epochs in {self.elapsed:.0f} s; best validation error "
                 f"{self.best_val:.4g} ({self.percent(self.best_val):.3f}% of bbox diagonal) "
                 f"at epoch {self.best_epoch}")

    # ------------------------------------------------------------------ checkpoints
    def _state(self) -> dict[str, Any]:
        return {
            "kind": "vcm-train-checkpoint", "version": 1,
            "topology_hash": self.topology.hash(), "n_frames": int(self.positions.shape[0]),
            "config": self.config.to_dict(), "seed": self.seed, "schedule": self.schedule,
            "lr": self.lr, "batch_size": self.batch_size,
            "laplacian_weight": self.laplacian_weight, "mixup": self.mixup,
            "val_split": self.val_split, "correction_target": self.correction_target,
            "folds": int(self.settings.folds), "open_gate": bool(self.settings.open_gate),
            "val_idx": self.val_idx, "train_idx": self.train_idx,
            "model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
            "epoch": self.epoch, "step": self.step, "elapsed": self.elapsed,
            "best_val": self.best_val, "best_epoch": self.best_epoch,
            "best_state": self.best_state, "initial_val": self.initial_val,
            "history": self.history.rows, "generator": self._gen.get_state(),
        }

    def save_checkpoint(self, path: str | os.PathLike[str]) -> None:
        """Write everything needed to resume (atomic; no pickle: :mod:`vcm.models.checkpoint`)."""
        data = ckpt.save(path, self._state(), _tensor_to_numpy)
        with atomic_write(path) as f:
            f.write(data)

    def load_checkpoint(self, path: str | os.PathLike[str]) -> None:
        """Restore a :meth:`save_checkpoint` file made for the same frames and topology.

        The file is parsed as raw arrays plus JSON (never unpickled); anything else, or a
        checkpoint whose contents do not fit this trainer, is an ``InputError`` naming it."""
        dev = self.device
        st = ckpt.load(path, lambda a: torch.from_numpy(a).to(dev))
        if not isinstance(st, dict) or st.get("kind") != "vcm-train-checkpoint":
            raise InputError("not a vcm training checkpoint", path)
        try:
            if st["topology_hash"] != self.topology.hash():
                raise TopologyMismatchError("checkpoint was made for another mesh", path)
            if (st["n_frames"] != self.positions.shape[0]
                    or ModelConfig.from_dict(st["config"]) != self.config
                    or not np.array_equal(st["val_idx"], self.val_idx)
                    or st.get("correction_target", "in_sample") != self.correction_target
                    or st.get("folds", self.settings.folds) != self.settings.folds
                    or st.get("open_gate", False) != self.settings.open_gate):
                raise InputError("checkpoint was made for other frames or another config",
                                 path)
            self.model.load_state_dict(st["model"])
            self.opt.load_state_dict(st["optimizer"])
            if st["best_state"] is not None and set(st["best_state"]) != set(
                    self.model.state_dict()):
                raise ValueError("best_state does not match the model")
            self._gen.set_state(st["generator"].cpu())
            history = [tuple(r) for r in st["history"]]
            scalars = {k: st[k] for k in ("epoch", "step", "elapsed", "best_val", "best_epoch",
                                          "initial_val")}
            best_state = st["best_state"]
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
            raise InputError(f"malformed training checkpoint ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else ''})", path) from None
        for k, v in scalars.items():
            setattr(self, k, v)
        self.best_state = best_state
        self.history.rows = history

    # ------------------------------------------------------------------ result
    def correction_kept(self) -> bool:
        """Whether the best epoch's correction beat the linear start on the validation frames by
        :data:`CORRECTION_MARGIN` (the start is fitted without those frames; the model that
        ships refits it on all of them, which on captures is worth more than a correction that
        wins by less: samba 0.70 % -> 0.18 % unseen)."""
        return (self.config.uses_linear_path() and self.best_epoch > 0
                and self.best_val < self.initial_val * (1 - CORRECTION_MARGIN))

    def best_model(self) -> MeshAutoencoder:
        """The kept weights; with the linear path, the start alone (gates 0) unless
        :meth:`correction_kept`."""
        m = copy.deepcopy(self.model)
        if self.best_state is not None:
            m.load_state_dict(self.best_state)
        if m.linear_path and not self.correction_kept():
            with torch.no_grad():
                m.gate_enc.zero_()
                m.gate_dec.zero_()
        return m.eval()

    def bundle(self, float16: bool = False) -> ModelBundle:
        """Export the best-validation model into a :class:`ModelBundle`."""
        from vcm.models.export import export_onnx

        model = self.best_model()
        refit = model.correction_is_off()
        latent_rms_validation = []
        if model.linear_path and len(self.val_idx):
            # The start as fitted on the training frames alone, on the validation block it did not
            # see: out of sample, the trailing components' latents are 10-30x their in-sample RMS
            # (dance's unseen frames), and ModelBundle.compact rounds the rows by these RMS.
            flat_v = self._x_numpy[self.val_idx].reshape(len(self.val_idx), -1).astype(np.float64)
            z_v = (flat_v - model.lin_mean.cpu().double().numpy()) @ model.lin_proj.cpu().double().numpy()
            latent_rms_validation = [float(f"{v:.4g}") for v in np.sqrt((z_v ** 2).mean(axis=0))]
        if refit:
            # The start was kept (no epoch of correction extrapolated better): the model is the
            # PCA, fitted now on every frame given, validation included (more poses, same kind).
            model.set_linear_path(self._x_numpy)
        enc, dec = export_onnx(model)
        latent_rms = []
        if model.linear_path:  # what ModelBundle.compact rounds the basis rows by
            flat = self._x_numpy.reshape(len(self._x_numpy), -1).astype(np.float64)
            z = (flat - model.lin_mean.cpu().double().numpy()) @ model.lin_proj.cpu().double().numpy()
            # 4 significant digits: the same JSON whatever BLAS summed the last bits in.
            latent_rms = [float(f"{v:.4g}") for v in np.sqrt((z ** 2).mean(axis=0))]
        data_hash = hashlib.sha256(self.positions.tobytes()).hexdigest()
        # The validation error of what is exported (before a refit): the start's when it is kept.
        val = self.initial_val if refit else self.best_val
        meta = {
            "data_sha256": data_hash, "n_frames": int(self.positions.shape[0]),
            "train_frames": int(len(self.train_idx)), "val_frames": int(len(self.val_idx)),
            "val_split": self.val_split,
            "epochs": int(self.epoch), "steps": int(self.step),
            "best_epoch": 0 if refit else self.best_epoch, "best_val_epoch": self.best_epoch,
            "seconds": round(self.elapsed, 2), "val_error": val,
            "val_error_percent_bbox": self.percent(val),
            "initial_val_error": self.initial_val, "bbox_diagonal": self.diag,
            "lr": self.lr, "schedule": self.schedule, "batch_size": self.batch_size,
            "laplacian_weight": self.laplacian_weight, "mixup": self.mixup, "seed": self.seed,
            "correction_target": self.correction_target,
            "device": str(self.device), "torch": torch.__version__,
            "parameters": model.n_parameters(),
            "vertex_counts": self.hierarchy.vertex_counts,
            "seam_levels": self.hierarchy.seam_levels,
            "channels": model.channels, "basis_size": model.encoder_blocks[0].conv.m,
            "history": [[r[0], round(r[1], 2), r[4]] for r in self.history.rows],
            "normalisation": self.config.normalisation, "latent_rms": latent_rms,
            "latent_rms_validation": latent_rms_validation,
            # 4 significant digits: an SVD's last bits depend on the BLAS thread count.
            "linear_start_errors": {k: float(f"{v:.4g}") for k, v in self.linear_start_errors.items()},
            "correction": "off (linear path refitted on every frame)" if refit else (
                "on" if model.linear_path else "pure network"),
        }
        return ModelBundle.create(
            encoder=enc, decoder=dec, topology=self.topology, normalisation=self.norm,
            n_latent_vertices=model.n_latent, latent_channels=model.latent_channels,
            latent_vertices=self.hierarchy.latent_vertices, config=self.requested_config.to_dict(),
            training=meta, hierarchy=self.hierarchy.to_arrays(), float16=float16,
            latent_names=[self.latent_names.get(int(v)) for v in self.hierarchy.latent_vertices])


def train(positions: np.ndarray, topology: Topology, config: ModelConfig | None = None,
          settings: TrainSettings | None = None, *, latent_names: Mapping[int, str] | None = None,
          resume: str | os.PathLike[str] | None = None, checkpoint: str | os.PathLike[str] | None = None,
          progress: bool = True, log: Callable[[str], None] | None = None,
          **overrides: Any) -> ModelBundle | PiecewiseRigidBundle:
    """Train an autoencoder on ``positions [T, V, 3]`` and return its :class:`ModelBundle`, or
    the piecewise-rigid model where it extrapolates better (``settings.start = "auto"``, the
    default: :func:`piecewise_candidate`).

    ``settings`` (:class:`TrainSettings`, keyword ``overrides`` replace single fields): the
    defaults train for at most ``DEFAULT_TIME_BUDGET`` seconds with lr 1e-3 and a cosine
    schedule, stop early on a validation plateau, and keep the best-validation weights
    (validation: the last ``val_fraction`` of the frames, see :class:`Trainer`).
    ``resume`` continues from a checkpoint file written through ``checkpoint`` (the same path
    may be given for both). The bundle holds the float model; :meth:`ModelBundle.compact` makes
    the small one that ``vcm train`` writes by default.
    """
    st = (settings or TrainSettings()).with_overrides(**overrides)
    tr = Trainer(positions, topology, config, st, latent_names=latent_names, log=log)
    if resume is not None and os.path.exists(resume):
        tr.load_checkpoint(resume)
    elif resume is not None:
        raise InputError("checkpoint file not found", resume)
    if resume is None and st.start == "auto":
        bundle = piecewise_candidate(tr)
        if bundle is not None:
            return bundle
    tr.fit(st.epochs, st.time_budget, progress=progress, checkpoint=checkpoint)
    return tr.bundle(float16=st.float16)


def piecewise_candidate(tr: Trainer) -> PiecewiseRigidBundle | None:
    """The piecewise-rigid model at the trainer's latent values, fitted on every frame, if
    :func:`~vcm.models.piecewise_rigid.choose_start` prefers it to the linear start on the
    trainer's validation blocks; None where it does not, or where the trainer has no linear
    path or no block validation (numpy; the network is then trained as before)."""
    if not (tr.requested_config.uses_linear_path() and tr.val_split == "block" and len(tr.val_idx)):
        return None
    values = tr.hierarchy.vertex_counts[-1] * tr.config.latent_channels + tr.norm.global_values
    choice = choose_start(tr.positions, tr.topology, tr.hierarchy.latent_vertices, tr.train_idx,
                          tr.val_idx, values)
    tr.log(f"piecewise-rigid start ({choice.regions} regions, width {choice.width}): "
           f"{tr.percent(choice.val_errors.get('piecewise-rigid', float('nan'))):.3f}% vs linear "
           f"{tr.percent(choice.val_errors.get('linear', float('nan'))):.3f}% on the validation "
           f"block, mean log ratio {choice.log_ratio:.3f} over {len(choice.block_errors.get('linear', []))}"
           f" blocks; {choice.chosen} kept")
    if choice.chosen != "piecewise-rigid":
        return None
    val = choice.val_errors["piecewise-rigid"]
    p = tr.positions.astype(np.float64)
    meta = {"training": {
        "data_sha256": hashlib.sha256(tr.positions.tobytes()).hexdigest(),
        "n_frames": int(len(p)), "train_frames": int(len(tr.train_idx)),
        "val_frames": int(len(tr.val_idx)), "val_split": tr.val_split,
        "start": choice.to_dict(), "val_error": float(f"{val:.6g}"),
        "val_error_percent_bbox": float(f"{tr.percent(val):.6g}"), "bbox_diagonal": tr.diag,
        "correction": "off (piecewise-rigid start refitted on every frame)", "best_epoch": 0}}
    return PiecewiseRigidBundle.fit(p, tr.topology, np.asarray(tr.hierarchy.latent_vertices[:choice.regions]),
                                    choice.decay, choice.components, error=val, metadata=meta)
