"""The four FutureNav losses. Each returns a scalar that stays connected to the graph even
when nothing in the batch is supervised (so DDP always sees the head's gradients)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fnav_data._core import NO_PREVIOUS_ACTION
from fnav_data.text import IGNORE_INDEX


def policy_loss(hidden: torch.Tensor, labels: torch.Tensor, lm_head: nn.Module,
                sample_weights: torch.Tensor | None = None) -> torch.Tensor:
    """Next-token CE on the labelled (action) tokens; the LM head runs only where needed.
    ``sample_weights [B]``: each sample's tokens count this much (a weighted mean over the
    supervised tokens); None weighs every token alike."""
    shifted_labels = labels[:, 1:]
    supervised = shifted_labels != IGNORE_INDEX
    if not supervised.any():
        return lm_head(hidden[:, :1]).sum() * 0.0
    logits = lm_head(hidden[:, :-1][supervised]).float()
    if sample_weights is None:
        return F.cross_entropy(logits, shifted_labels[supervised])
    per_token = F.cross_entropy(logits, shifted_labels[supervised], reduction="none")
    weights = sample_weights.to(per_token.device, per_token.dtype)[:, None].expand_as(supervised)[supervised]
    return (per_token * weights).sum() / weights.sum().clamp(min=torch.finfo(per_token.dtype).tiny)


def inverse_loss(logits: torch.Tensor, previous_actions: torch.Tensor) -> torch.Tensor:
    """CE against the action that led from frame t-1 to t; -1 (episode start) is ignored."""
    known = previous_actions != NO_PREVIOUS_ACTION
    if not known.any():
        return logits.sum() * 0.0
    return F.cross_entropy(logits[known].float(), previous_actions[known])


def masked_mse(prediction: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over samples with a target (never an invented one)."""
    if not mask.any():
        return prediction.sum() * 0.0
    return F.mse_loss(prediction[mask].float(), target[mask].float())
