"""Open-loop evaluation over held-out loader batches: policy and inverse-dynamics accuracy, and
how well the forward / generation heads predict the next frame's spatial feature, each against
a baseline (majority class; chance; copying the current frame's feature).

One backbone forward per batch serves every metric.

**Policy accuracy, and why teacher forcing gives the greedy answer.** The policy emits the
action name as text and the released agent decodes greedily and parses the text. The first
answer token alone cannot tell the actions apart (Qwen splits ``TURN_LEFT`` / ``TURN_RIGHT``
into tokens that share their first one), so the whole answer is checked. The batch holds the
true answer teacher-forced, and the greedy path equals it for as long as each argmax equals the
next answer token, so one forward decides whether greedy decoding emits exactly the true action
name and then an end-of-answer token (``answer_end_token_ids``, Qwen's ``<|im_end|>``). Such a
text parses to the true action, so the sample is correct. Any other greedy text counts as wrong,
even one the released parser would still map to the right action (e.g. ``"TURN_LEFT."``), so
this is a lower bound on the parsed accuracy and equals it for a model that answers in the
trained format. Per class means per *true* class.

**What a wrong sample predicted** (the confusion matrix, given the actions' answer tokens). The
same argument names it: greedy decoding follows the true answer up to the first position whose
argmax differs, and emits that argmax there. When exactly one action's answer starts with that
path, greedy is on its way to that action (``TURN_RIGHT`` for a ``TURN_LEFT`` whose second token
went wrong); otherwise, or when every answer token matched and no end token followed, the sample
counts as ``other``: knowing more would need more forwards. Correct samples are the diagonal.

**Baselines.** The majority-class baseline is the share of the most frequent true class in the
evaluated set (not in the training data). Inverse dynamics: chance is 0.25, and the majority
baseline is taken over the evaluated previous actions. Forward / gen: predicting the next
frame's feature as the current frame's cached feature: the loader gives it with
``FutureNavDataset(..., current_targets=True)`` (``current_targets [B, D]`` and
``current_target_mask [B]``); without them the baseline is reported as absent.

**Masks.** A sample without labelled answer tokens is left out of the policy accuracy, one at an
episode start (``prev_action_labels == -1``) out of inverse dynamics, one without a next-frame
target (``next_target_mask`` False) out of forward / gen, and one without an answer also out of
forward (its head reads the last action token). Each exclusion is counted.

MSE is the mean over the feature dimensions (the training loss's reduction), averaged over
samples; cosine similarity is averaged over samples. Both are in the feature cache's space (the
heads' outputs mapped back from ``target_norm``); ``head_space_mse`` is the MSE in the space the
heads were trained in, what the training loss reports (the same for ``target_norm="none"``).

The result is a JSON-serialisable dict; it keeps the raw sums, so :func:`merge_open_loop`
combines the results of several ranks or shards exactly.

Why one module of ~590 lines: the one pass and its report share every intermediate (per-class
counts, paired feature rows, the baselines of the same batches); most of its length is the policy
accuracy's teacher-forcing argument below and the table's formatting.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from fnav_train.actions import ACTION_NAMES
from fnav_train.atomic import write_text
from fnav_data._core import NO_PREVIOUS_ACTION
from fnav_data.text import IGNORE_INDEX
from fnav_train.model.batch import BatchContractError, check_batch_keys, locate_sequence_layout
from fnav_train.model.futurenav import FutureNavModel, HeadSummaries

#: Keys the evaluation reads beyond the model's batch contract (the copy-current baseline).
BASELINE_KEYS = ("current_targets", "current_target_mask")
INVERSE_CHANCE = 0.25
POLICY_METHOD = "teacher-forced greedy: exact answer tokens, then an end token"
RESULTS_VERSION = 1
#: Heads evaluated against the next frame's feature.
WORLD_HEADS = ("forward", "gen")


# ------------------------------------------------------------------------- accumulation
class _ClassCounts:
    """Per-true-class sample and correct counts, and with ``predicted_columns`` the confusion
    matrix (rows: true class; columns: predicted class, the policy's last one ``other``)."""

    def __init__(self, classes: int, predicted_columns: int | None = None):
        self.samples = [0] * classes
        self.correct = [0] * classes
        self.confusion = None if predicted_columns is None else [[0] * predicted_columns for _ in range(classes)]
        self.excluded = 0

    def add(self, truth: torch.Tensor, correct: torch.Tensor, predicted: list[int] | None = None) -> None:
        for label, ok in zip(truth.tolist(), correct.tolist()):
            self.samples[label] += 1
            self.correct[label] += int(ok)
        if self.confusion is not None and predicted is not None:
            for label, column in zip(truth.tolist(), predicted, strict=True):
                self.confusion[label][column] += 1

    def raw(self) -> dict[str, Any]:
        raw = {"samples_per_class": list(self.samples), "correct_per_class": list(self.correct),
               "excluded": self.excluded}
        if self.confusion is not None:
            raw["confusion"] = [list(row) for row in self.confusion]
        return raw


class _FeatureError:
    """Sums for MSE (mean over dims) and cosine similarity over samples."""

    def __init__(self):
        self.samples = 0
        self.dims = 0
        self.sum_squared_error = 0.0
        self.sum_cosine = 0.0

    def add(self, prediction: torch.Tensor, target: torch.Tensor) -> None:
        if prediction.shape[0] == 0:
            return
        prediction, target = prediction.double(), target.double()
        self.samples += prediction.shape[0]
        self.dims = prediction.shape[-1]
        self.sum_squared_error += float((prediction - target).pow(2).sum())
        self.sum_cosine += float(F.cosine_similarity(prediction, target, dim=-1, eps=1e-12).sum())

    def raw(self) -> dict[str, Any]:
        return {"samples": self.samples, "dims": self.dims, "sum_squared_error": self.sum_squared_error,
                "sum_cosine": self.sum_cosine}


class OpenLoopAccumulator:
    """Adds batches one at a time (:meth:`add_batch`); :meth:`results` gives the dict. Put the
    model in eval mode first (:func:`evaluate_open_loop` does)."""

    def __init__(self, model: FutureNavModel, end_token_ids: Iterable[int] | None = None,
                 action_token_ids: Mapping[str, Sequence[int]] | None = None):
        self.model = model
        ends = model.config.answer_end_token_ids if end_token_ids is None else tuple(end_token_ids)
        if not ends:
            raise ValueError("open-loop policy accuracy needs the answer's end token ids (answer_end_token_ids)")
        self.end_token_ids = tuple(int(i) for i in ends)
        self.heads = [name for name in WORLD_HEADS if model.config.objectives.enabled(name)]
        self.evaluate_inverse = model.config.objectives.enabled("inverse")
        self.batches = 0
        self.samples = 0
        # Each action's answer tokens, in ACTION_NAMES order: what names a wrong sample's prediction.
        self.action_token_ids = (None if action_token_ids is None
                                 else [[int(t) for t in action_token_ids[name]] for name in ACTION_NAMES])
        classes = len(ACTION_NAMES)
        self.policy = _ClassCounts(classes, None if action_token_ids is None else classes + 1)
        self.inverse = _ClassCounts(classes, classes)
        # The samples whose previous shown frame is frame t-1 (the label's own pair of frames).
        self.inverse_adjacent = _ClassCounts(classes, classes)
        self.frame_gaps_given = False
        self.world: dict[str, dict[str, Any]] = {
            name: {"model": _FeatureError(), "head_space": _FeatureError(), "paired_model": _FeatureError(),
                   "paired_head_space": _FeatureError(), "copy_current": _FeatureError(),
                   "copy_current_head_space": _FeatureError(), "excluded_no_target": 0, "excluded_no_action": 0,
                   "excluded_no_current_target": 0}
            for name in self.heads
        }
        self.baseline_given = False

    @torch.no_grad()
    def add_batch(self, batch: Mapping[str, Any]) -> None:
        batch = dict(batch)
        current_targets = batch.pop("current_targets", None)
        current_mask = batch.pop("current_target_mask", None)
        frame_gaps = batch.pop("previous_frame_gap", None)
        check_batch_keys(batch)
        for key in ("input_ids", "labels", "action_labels"):
            if batch.get(key) is None:
                raise BatchContractError(f"open-loop evaluation needs {key!r} in every batch")
        if current_mask is not None and current_targets is None:
            raise BatchContractError("the batch has current_target_mask but no current_targets")
        # Checked before anything is counted, so a refused batch leaves the sums as they were.
        _check_actions(batch["action_labels"], "action_labels")
        if self.evaluate_inverse:
            if batch.get("prev_action_labels") is None:
                raise BatchContractError("inverse-dynamics accuracy needs 'prev_action_labels' in the batch")
            previous = batch["prev_action_labels"]
            _check_actions(previous[previous != NO_PREVIOUS_ACTION], "prev_action_labels")
        if self.heads and batch.get("next_targets") is None:
            raise BatchContractError("forward/gen evaluation needs 'next_targets' (the feature cache's) in the batch")
        if current_targets is not None and self.heads and current_targets.shape != batch["next_targets"].shape:
            raise BatchContractError(f"current_targets has shape {tuple(current_targets.shape)}, next_targets "
                                     f"{tuple(batch['next_targets'].shape)}")
        model = self.model
        device = next(model.parameters()).device
        batch = {key: value.to(device) if isinstance(value, torch.Tensor) else value for key, value in batch.items()}
        labels = batch["labels"]
        layout = locate_sequence_layout(
            batch["input_ids"], batch.get("attention_mask"), labels, batch.get("mm_token_type_ids"),
            batch.get("image_grid_thw"), model.merge_size, model.config.answer_end_token_ids,
        )
        hidden = model._hidden_states(
            batch["input_ids"], batch.get("attention_mask"), batch.get("mm_token_type_ids"),
            batch.get("pixel_values"), batch.get("image_grid_thw"), batch.get("images_vggt"), layout,
            spatial_features=batch.get("spatial_features"),
        )
        self.batches += 1
        self.samples += hidden.shape[0]
        self._add_policy(hidden, labels, batch["action_labels"])
        needs_summary = self.evaluate_inverse or self.heads
        summary = HeadSummaries(hidden, layout) if needs_summary else None
        if self.evaluate_inverse:
            self._add_inverse(summary, batch.get("prev_action_labels"), frame_gaps)
        if self.heads:
            self._add_world(summary, layout.has_action, batch, current_targets, current_mask)

    def _add_policy(self, hidden: torch.Tensor, labels: torch.Tensor, action_labels: torch.Tensor) -> None:
        ends = torch.tensor(self.end_token_ids, device=labels.device)
        action_tokens = (labels != IGNORE_INDEX) & ~torch.isin(labels, ends)
        rows, positions = torch.nonzero(action_tokens, as_tuple=True)
        has_answer = action_tokens.any(dim=1)
        # Each answer token is predicted at the position before it; the end of the answer at the
        # last answer token: logits only there.
        last = torch.where(action_tokens, torch.arange(labels.shape[1], device=labels.device), -1).amax(dim=1)
        answer_rows = torch.nonzero(has_answer).flatten()
        if positions.numel() and int(positions.min()) == 0:
            raise BatchContractError("a labelled answer token at position 0 has no position that predicts it")
        read_rows = torch.cat((rows, answer_rows))
        read_positions = torch.cat((positions - 1, last[answer_rows]))
        predicted = model_argmax(self.model, hidden, read_rows, read_positions)
        answer_tokens = labels[rows, positions]
        tokens_match = predicted[: rows.numel()] == answer_tokens
        ends_match = torch.isin(predicted[rows.numel():], ends)
        # A sample is right when every answer token matches and the end follows.
        correct = torch.ones(labels.shape[0], dtype=torch.bool, device=labels.device)
        correct[rows[~tokens_match]] = False
        correct[answer_rows[~ends_match]] = False
        truth = action_labels.to(labels.device)
        guessed = None
        if self.action_token_ids is not None:
            guessed = self._predicted_actions(rows.tolist(), answer_tokens.tolist(),
                                              predicted[: rows.numel()].tolist(), answer_rows.tolist(),
                                              correct[answer_rows].tolist(), truth[answer_rows].tolist())
        self.policy.add(truth[has_answer].cpu(), correct[has_answer].cpu(), guessed)
        self.policy.excluded += int((~has_answer).sum())

    def _predicted_actions(self, rows: list[int], answer: list[int], emitted: list[int], answer_rows: list[int],
                           correct: list[bool], truth: list[int]) -> list[int]:
        """Per answer row, the action greedy decoding is on its way to (the module doc), or
        ``other`` (the column after the actions)."""
        other = len(ACTION_NAMES)
        paths: dict[int, list[int]] = {row: [] for row in answer_rows}
        diverged: set[int] = set()
        for row, true_token, token in zip(rows, answer, emitted):  # in row, then position order
            if row in diverged:
                continue
            paths[row].append(token)
            if token != true_token:
                diverged.add(row)
        guessed = []
        for row, ok, label in zip(answer_rows, correct, truth):
            if ok:
                guessed.append(label)
                continue
            path = paths[row]
            matches = [index for index, ids in enumerate(self.action_token_ids) if ids[: len(path)] == path]
            guessed.append(matches[0] if row in diverged and len(matches) == 1 else other)
        return guessed

    def _add_inverse(self, summary: HeadSummaries, prev_action_labels: torch.Tensor,
                     frame_gaps: torch.Tensor | None) -> None:
        logits = self.model.inverse_head(summary.inverse_input())
        previous = prev_action_labels.to(logits.device)
        known = previous != NO_PREVIOUS_ACTION
        guessed = logits.argmax(dim=-1)
        correct = guessed == previous
        self.inverse.add(previous[known].cpu(), correct[known].cpu(), guessed[known].tolist())
        self.inverse.excluded += int((~known).sum())
        if frame_gaps is not None:
            self.frame_gaps_given = True
            adjacent = known & (frame_gaps.to(logits.device) == 1)
            self.inverse_adjacent.add(previous[adjacent].cpu(), correct[adjacent].cpu(), guessed[adjacent].tolist())
            self.inverse_adjacent.excluded += int((known & ~adjacent).sum())

    def _add_world(self, summary, has_action, batch, current_targets, current_mask) -> None:
        model = self.model
        targets = batch["next_targets"]
        device = targets.device
        batch_size = targets.shape[0]
        target_mask = batch.get("next_target_mask")
        target_mask = torch.ones(batch_size, dtype=torch.bool, device=device) if target_mask is None else target_mask
        target_mask = target_mask.bool()
        if current_targets is not None:
            self.baseline_given = True
            current_targets = current_targets.to(device).float()
            current_mask = (torch.ones(batch_size, dtype=torch.bool, device=device) if current_mask is None
                            else current_mask.to(device).bool())
        targets = targets.float()
        head_targets = model.target_norm.normalise(targets)
        inputs = {
            "forward": torch.cat((summary.last_image, summary.action), dim=-1),
            "gen": torch.cat((summary.context, summary.current_image), dim=-1),
        }
        for name in self.heads:
            sums = self.world[name]
            prediction = getattr(model, f"{name}_head")(inputs[name]).float()
            features = model.target_norm.denormalise(prediction)
            evaluated = target_mask.clone()
            sums["excluded_no_target"] += int((~target_mask).sum())
            if name == "forward":
                # forward_head reads the last action token; without an answer there is none.
                no_action = target_mask & ~has_action.to(device)
                sums["excluded_no_action"] += int(no_action.sum())
                evaluated &= has_action.to(device)
            sums["model"].add(features[evaluated], targets[evaluated])
            sums["head_space"].add(prediction[evaluated], head_targets[evaluated])
            if current_targets is None:
                continue
            paired = evaluated & current_mask
            sums["excluded_no_current_target"] += int((evaluated & ~current_mask).sum())
            sums["paired_model"].add(features[paired], targets[paired])
            sums["paired_head_space"].add(prediction[paired], head_targets[paired])
            sums["copy_current"].add(current_targets[paired], targets[paired])
            sums["copy_current_head_space"].add(
                model.target_norm.normalise(current_targets[paired]), head_targets[paired])

    def raw(self) -> dict[str, Any]:
        """Counts and sums only (what :func:`merge_open_loop` adds up)."""
        return {
            "batches": self.batches,
            "samples": self.samples,
            "policy": self.policy.raw(),
            "inverse": self.inverse.raw() if self.evaluate_inverse else None,
            "inverse_adjacent": (self.inverse_adjacent.raw() if self.evaluate_inverse and self.frame_gaps_given
                                 else None),
            **{
                name: ({key: (value.raw() if isinstance(value, _FeatureError) else value)
                        for key, value in self.world[name].items()}
                       | {"baseline_given": self.baseline_given})
                if name in self.world else None
                for name in WORLD_HEADS
            },
        }

    def results(self) -> dict[str, Any]:
        return _derive(self.raw(), target_norm=self.model.config.target_norm)


def model_argmax(model: FutureNavModel, hidden: torch.Tensor, rows: torch.Tensor, positions: torch.Tensor):
    """Greedy next token at ``hidden[rows, positions]``: the LM head runs only there (a 150k-word
    head over every position of a 3000-token batch would be gigabytes)."""
    if rows.numel() == 0:
        return torch.zeros(0, dtype=torch.long, device=hidden.device)
    return model.lm_head(hidden[rows, positions]).argmax(dim=-1)


def _check_actions(labels: torch.Tensor, key: str) -> None:
    if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= len(ACTION_NAMES)):
        raise BatchContractError(f"{key} holds values outside 0..{len(ACTION_NAMES) - 1}: {labels.unique().tolist()}")


# ----------------------------------------------------------------------------- metrics
def _accuracy(raw: Mapping[str, Any], chance: float | None = None) -> dict[str, Any]:
    samples, correct = raw["samples_per_class"], raw["correct_per_class"]
    total, right = sum(samples), sum(correct)
    majority = max(range(len(samples)), key=lambda k: samples[k]) if total else None
    result = {
        "samples": total,
        "correct": right,
        "accuracy": right / total if total else None,
        "excluded": raw["excluded"],
        "per_class": {
            name: {"samples": n, "correct": c, "accuracy": c / n if n else None}
            for name, n, c in zip(ACTION_NAMES, samples, correct)
        },
        # The most frequent class of the evaluated set itself, not of the training data.
        "majority_baseline": {
            "class": ACTION_NAMES[majority] if majority is not None else None,
            "accuracy": samples[majority] / total if total else None,
        },
        "raw": dict(raw),
    }
    if raw.get("confusion") is not None:
        columns = list(ACTION_NAMES) + ["other"] * (len(raw["confusion"][0]) - len(ACTION_NAMES))
        result["confusion"] = {name: dict(zip(columns, row)) for name, row in zip(ACTION_NAMES, raw["confusion"])}
    if chance is not None:
        result["chance"] = chance
    return result


def _error(raw: Mapping[str, Any]) -> dict[str, Any]:
    samples = raw["samples"]
    return {
        "samples": samples,
        "mse": raw["sum_squared_error"] / (samples * raw["dims"]) if samples else None,
        "cosine": raw["sum_cosine"] / samples if samples else None,
    }


def _world(raw: Mapping[str, Any]) -> dict[str, Any]:
    result = {
        **_error(raw["model"]),
        "head_space_mse": _error(raw["head_space"])["mse"],
        "excluded_no_target": raw["excluded_no_target"],
        "excluded_no_action": raw["excluded_no_action"],
        "copy_current": None,
    }
    if raw["baseline_given"]:
        model, baseline = _error(raw["paired_model"]), _error(raw["copy_current"])
        result["copy_current"] = {
            # Model and baseline on the same samples: those with current and next targets.
            "samples": baseline["samples"],
            "excluded_no_current_target": raw["excluded_no_current_target"],
            "mse": baseline["mse"],
            "cosine": baseline["cosine"],
            "head_space_mse": _error(raw["copy_current_head_space"])["mse"],
            "model_mse": model["mse"],
            "model_cosine": model["cosine"],
            "model_head_space_mse": _error(raw["paired_head_space"])["mse"],
        }
    result["raw"] = {key: value for key, value in raw.items()}
    return result


def _derive(raw: Mapping[str, Any], target_norm: str) -> dict[str, Any]:
    return {
        "version": RESULTS_VERSION,
        "batches": raw["batches"],
        "samples": raw["samples"],
        "target_norm": target_norm,
        "policy": {"method": POLICY_METHOD, **_accuracy(raw["policy"])},
        "inverse": _accuracy(raw["inverse"], chance=INVERSE_CHANCE) if raw["inverse"] is not None else None,
        "inverse_adjacent": (_accuracy(raw["inverse_adjacent"], chance=INVERSE_CHANCE)
                             if raw.get("inverse_adjacent") is not None else None),
        **{name: _world(raw[name]) if raw[name] is not None else None for name in WORLD_HEADS},
    }


def _raw_of(results: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "batches": results["batches"],
        "samples": results["samples"],
        "policy": results["policy"]["raw"],
        "inverse": results["inverse"]["raw"] if results["inverse"] is not None else None,
        "inverse_adjacent": (results["inverse_adjacent"]["raw"] if results.get("inverse_adjacent") is not None
                             else None),
        **{name: results[name]["raw"] if results[name] is not None else None for name in WORLD_HEADS},
    }


def _add_raw(a: Any, b: Any) -> Any:
    if a is None or b is None:
        if a is not b:
            raise ValueError("open-loop results to merge evaluated different metrics")
        return None
    if isinstance(a, dict):
        if set(a) != set(b):
            raise ValueError(f"open-loop results to merge disagree on keys: {sorted(set(a) ^ set(b))}")
        return {key: _merge_dims(a[key], b[key]) if key == "dims" else _add_raw(a[key], b[key]) for key in a}
    if isinstance(a, list):
        return [_add_raw(x, y) for x, y in zip(a, b, strict=True)]
    if isinstance(a, bool):
        return a or b
    return a + b


def _merge_dims(a: int, b: int) -> int:
    """A feature width is not a count: 0 (nothing evaluated) takes the other's; two must agree."""
    if a and b and a != b:
        raise ValueError(f"open-loop results to merge have different feature widths: {a} and {b}")
    return a or b


def merge_open_loop(results: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """One result from the results of disjoint parts (ranks, shards): counts and sums add up."""
    results = list(results)
    if not results:
        raise ValueError("merge_open_loop needs at least one result")
    norms = {r["target_norm"] for r in results}
    if len(norms) != 1:
        raise ValueError(f"open-loop results to merge use different target_norm: {sorted(norms)}")
    merged = _raw_of(results[0])
    for result in results[1:]:
        merged = _add_raw(merged, _raw_of(result))
    return _derive(merged, target_norm=norms.pop())


# ----------------------------------------------------------------------------- entry point
def evaluate_open_loop(
    model: FutureNavModel,
    batches: Iterable[Mapping[str, Any]],
    *,
    max_batches: int | None = None,
    end_token_ids: Iterable[int] | None = None,
    action_token_ids: Mapping[str, Sequence[int]] | None = None,
) -> dict[str, Any]:
    """Evaluates ``model`` over loader batches (keys of ``fnav_data.loader.BATCH_KEYS``, plus
    optional ``current_targets`` / ``current_target_mask`` for the copy-current baseline).
    Returns a JSON-serialisable dict (see the module doc; :func:`format_open_loop` prints it).
    The heads of disabled objectives are untrained and not evaluated (their entries are None).
    ``end_token_ids``: tokens that end the answer (default ``answer_end_token_ids``);
    ``action_token_ids``: each action name's answer tokens, for the policy's confusion matrix
    (absent without them)."""
    accumulator = OpenLoopAccumulator(model, end_token_ids, action_token_ids)
    was_training = model.training
    model.eval()
    try:
        for index, batch in enumerate(batches):
            if max_batches is not None and index >= max_batches:
                break
            accumulator.add_batch(batch)
    finally:
        model.train(was_training)
    return accumulator.results()


# ----------------------------------------------------------------------------- output
def _number(value: float | None, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.{digits}f}"


def _accuracy_table(title: str, section: Mapping[str, Any], baseline_lines: list[str]) -> list[str]:
    lines = [title, f"  {'class':<14}{'samples':>9}{'correct':>9}{'accuracy':>10}"]
    for name, row in section["per_class"].items():
        lines.append(f"  {name:<14}{row['samples']:>9}{row['correct']:>9}{_number(row['accuracy']):>10}")
    lines.append(f"  {'all':<14}{section['samples']:>9}{section['correct']:>9}{_number(section['accuracy']):>10}")
    majority = section["majority_baseline"]
    lines.append(f"  baseline: majority class of this set ({majority['class'] or '-'}) "
                 f"{_number(majority['accuracy'])}" + "".join(baseline_lines))
    confusion = section.get("confusion")
    if confusion:
        columns = list(next(iter(confusion.values())))
        lines.append("  predicted (share of each true class's samples)")
        lines.append(f"  {'true':<14}" + "".join(f"{name:>14}" for name in columns))
        for name, row in confusion.items():
            total = sum(row.values())
            lines.append(f"  {name:<14}" + "".join(f"{_number(row[c] / total if total else None, 3):>14}"
                                                    for c in columns))
    return lines


def format_open_loop(results: Mapping[str, Any]) -> str:
    """A printed table of :func:`evaluate_open_loop`'s result."""
    lines = [f"open-loop evaluation: {results['samples']} samples in {results['batches']} batches"]
    policy = results["policy"]
    lines += _accuracy_table(
        f"policy ({policy['method']}; {policy['excluded']} without an answer left out)", policy, [])
    inverse = results["inverse"]
    if inverse is not None:
        lines += _accuracy_table(
            f"inverse dynamics (previous action; {inverse['excluded']} at an episode start left out)", inverse,
            [f", chance {_number(inverse['chance'], 2)}"])
    adjacent = results.get("inverse_adjacent")
    if adjacent is not None:
        lines += _accuracy_table(
            f"inverse dynamics where the previous shown frame is frame t-1 (the label's own pair; "
            f"{adjacent['excluded']} with a linspace-spread history left out)", adjacent,
            [f", chance {_number(adjacent['chance'], 2)}"])
    world = [(name, results[name]) for name in WORLD_HEADS if results[name] is not None]
    if world:
        normalised = results["target_norm"] != "none"
        space = f"; head MSE: in the heads' {results['target_norm']} space" if normalised else ""
        lines.append(f"next-frame feature vs copying the current frame's (MSE: mean over dims; cosine: mean over "
                     f"samples{space})")
        columns = [("head", 9, "<"), ("samples", 9, ">"), ("MSE", 12, ">"), ("cosine", 9, ">")]
        columns += [("head MSE", 12, ">")] if normalised else []
        columns += [("| paired", 10, ">"), ("MSE", 12, ">"), ("cosine", 9, ">"), ("copy MSE", 12, ">"),
                    ("copy cos", 10, ">")]
        lines.append("  " + "".join(f"{title:{align}{width}}" for title, width, align in columns))
        for name, row in world:
            cells = [name, row["samples"], _number(row["mse"], 6), _number(row["cosine"])]
            cells += [_number(row["head_space_mse"], 6)] if normalised else []
            baseline = row["copy_current"]
            if baseline is None:
                cells += ["| -", "-", "-", "-", "-"]
            else:
                cells += [f"| {baseline['samples']}", _number(baseline["model_mse"], 6),
                          _number(baseline["model_cosine"]), _number(baseline["mse"], 6), _number(baseline["cosine"])]
            lines.append("  " + "".join(f"{cell:{align}{width}}" for cell, (_, width, align) in zip(cells, columns)))
        for name, row in world:
            excluded = [f"{row['excluded_no_target']} without a next-frame target"]
            if name == "forward":
                excluded.append(f"{row['excluded_no_action']} without an answer")
            baseline = row["copy_current"]
            if baseline is None:
                excluded.append("no copy-current baseline (the batches had no current_targets)")
            else:
                excluded.append(f"{baseline['excluded_no_current_target']} more without a current-frame target "
                                "(paired columns only)")
            lines.append(f"  {name} left out: " + ", ".join(excluded))
    return "\n".join(lines)


def write_open_loop(results: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Writes the results as JSON, atomically (a temporary file beside ``path``, renamed)."""
    return write_text(path, json.dumps(results, indent=2, sort_keys=True, allow_nan=False) + "\n")


__all__ = [
    "BASELINE_KEYS",
    "INVERSE_CHANCE",
    "OpenLoopAccumulator",
    "evaluate_open_loop",
    "format_open_loop",
    "merge_open_loop",
    "write_open_loop",
]
