"""The space the forward and generation heads predict in: the cached spatial features as they are
(``none``, the paper), standardised per dimension, or whitened with the cache's ZCA matrix.

The statistics come from the feature cache (``fnav-data encode-features`` writes the per-dimension
mean and std; ``fnav-data feature-stats`` the covariance and whitening matrix) and live in the
model as buffers, so a checkpoint carries the space its heads were trained in. Targets are mapped
into that space before the MSE; :meth:`TargetNormaliser.denormalise` maps predictions back.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from fnav_train.model.config import TARGET_NORMS
from fnav_train.errors import FnavTrainError


class TargetStatisticsError(FnavTrainError, ValueError):
    """A target normalisation that needs statistics has none, or statistics that do not fit."""


class TargetNormaliser(nn.Module):
    """``none``: identity. ``standardise``: ``(t - mean) / std``. ``whiten``: ``(t - mean) @ W``
    with the symmetric ZCA matrix ``W`` (identity covariance over the cache).

    Buffers (in the state dict, so checkpoints keep them): ``mean [D]`` and ``scale [D]``
    (``1 / std``, a dimension with std 0 gets scale 0: it is constant, nothing to predict) for
    ``standardise``; ``mean [D]`` and ``whitening [D, D]`` for ``whiten``; ``loaded`` (whether
    statistics were set). ``none`` has no buffers, so released checkpoints load unchanged.
    """

    def __init__(self, mode: str, dim: int):
        super().__init__()
        if mode not in TARGET_NORMS:
            raise ValueError(f"target_norm must be one of {TARGET_NORMS}, got {mode!r}")
        self.mode = mode
        self.dim = int(dim)
        if mode == "none":
            return
        self.register_buffer("loaded", torch.zeros((), dtype=torch.bool))
        self.register_buffer("mean", torch.zeros(dim))
        if mode == "standardise":
            self.register_buffer("scale", torch.zeros(dim))
        else:
            self.register_buffer("whitening", torch.zeros(dim, dim))

    # --------------------------------------------------------------------- statistics
    def set_statistics(self, mean: Any, std: Any = None, whitening: Any = None, source: str = "statistics") -> None:
        """Sets the buffers from arrays (``std`` for ``standardise``, ``whitening`` for ``whiten``)."""
        if self.mode == "none":
            return
        mean = self._vector(mean, "mean", source)
        if self.mode == "standardise":
            if std is None:
                raise TargetStatisticsError(f"target_norm 'standardise' needs the per-dimension std ({source})")
            std = self._vector(std, "std", source)
            if (std < 0).any():
                raise TargetStatisticsError(f"{source}: std has negative entries")
            self.scale.copy_(torch.where(std > 0, 1.0 / std.clamp_min(1e-30), torch.zeros_like(std)))
        else:
            if whitening is None:
                raise TargetStatisticsError(
                    f"target_norm 'whiten' needs the whitening matrix ({source}); compute it with "
                    "`fnav-data feature-stats DATASET NAME`"
                )
            w = torch.from_numpy(np.array(whitening, dtype=np.float32))
            if tuple(w.shape) != (self.dim, self.dim):
                raise TargetStatisticsError(
                    f"{source}: whitening has shape {tuple(w.shape)}, the targets need ({self.dim}, {self.dim})"
                )
            if not torch.isfinite(w).all():
                raise TargetStatisticsError(f"{source}: whitening has non-finite entries")
            self.whitening.copy_(w)
        self.mean.copy_(mean)
        self.loaded.fill_(True)

    def set_from_feature_cache(self, cache: Any) -> None:
        """Takes the statistics of an open feature cache (``fnav_data.features.open_features(dataset, name)``):
        ``cache.mean``/``cache.std``, and ``cache.whitening`` for ``whiten``."""
        if self.mode == "none":
            return
        source = f"feature cache {getattr(cache, 'name', '?')!r}"
        whitening = cache.whitening if self.mode == "whiten" else None
        self.set_statistics(cache.mean, cache.std, whitening, source=source)

    def _vector(self, values: Any, what: str, source: str) -> torch.Tensor:
        v = torch.from_numpy(np.array(values, dtype=np.float32))
        if tuple(v.shape) != (self.dim,):
            raise TargetStatisticsError(f"{source}: {what} has shape {tuple(v.shape)}, the targets need ({self.dim},)")
        if not torch.isfinite(v).all():
            raise TargetStatisticsError(f"{source}: {what} has non-finite entries")
        return v

    def _check_loaded(self) -> None:
        if self.mode != "none" and not bool(self.loaded):
            raise TargetStatisticsError(
                f"target_norm is {self.mode!r} but no statistics are set: call "
                "model.set_target_statistics(fnav_data.features.open_features(DATASET, NAME)) before training"
            )

    # ------------------------------------------------------------------------ mapping
    def normalise(self, targets: torch.Tensor) -> torch.Tensor:
        """Feature-space targets ``[B, D]`` -> the heads' space (float32)."""
        targets = targets.float()
        if self.mode == "none":
            return targets
        self._check_loaded()
        # float32 whatever dtype the model was cast to (a bf16 whitening matrix would be lossy).
        centred = targets - self.mean.float()
        if self.mode == "standardise":
            return centred * self.scale.float()
        return centred @ self.whitening.float()  # W is symmetric

    def denormalise(self, predictions: torch.Tensor) -> torch.Tensor:
        """Head outputs ``[B, D]`` -> feature space (float32). A dimension standardised away
        (std 0) comes back as its mean; ``whiten`` inverts ``W`` in float64 (exact up to the
        directions that ``eps`` damped, which it restores)."""
        predictions = predictions.float()
        if self.mode == "none":
            return predictions
        self._check_loaded()
        mean = self.mean.float()
        if self.mode == "standardise":
            scale = self.scale.float()
            std = torch.where(scale > 0, 1.0 / scale.clamp_min(1e-30), torch.zeros_like(scale))
            return predictions * std + mean
        solved = torch.linalg.solve(self.whitening.double(), predictions.double().T).T
        return solved.float() + mean

    def extra_repr(self) -> str:
        return f"mode={self.mode!r}, dim={self.dim}"
