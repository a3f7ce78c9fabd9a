"""The parameter groups of :class:`fnav_train.model.futurenav.FutureNavModel`, by parameter name:
each has its own learning rate and weight decay in training (:mod:`fnav_train.train.optim`), and
``fnav-train plan`` counts the parameters of each (:mod:`fnav_train.run.plan`)."""

from __future__ import annotations


PARAM_GROUPS = ("language_model", "merger", "heads", "vision")


def param_group_of(name: str) -> str | None:
    """The parameter group a (trainable) parameter belongs to, by its name in FutureNavModel."""
    if name.startswith(("model.language_model.", "lm_head.")):
        return "language_model"
    if name.startswith(("model.visual.merger.", "model.visual.deepstack_merger_list.", "merger_vggt.")):
        return "merger"
    if name.startswith("model.visual."):
        return "vision"
    if name.startswith(("forward_head.", "inverse_head.", "gen_head.")):
        return "heads"
    return None
