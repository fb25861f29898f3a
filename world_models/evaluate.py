"""Evaluation of trained world models: prediction error and gate/latent statistics.

Two kinds of rollouts are used, both in eval mode (no gate noise) without gradients:
    autoregressive (teacher_prob = 0): after the first k inputs the model feeds back its own
        predictions; this gives the prediction errors (supplement Table 3, Fig. 18).
    filtering (teacher_prob = 1): every input is the real observation; this gives the gate
        statistics and latent usage, as the paper "feeds in all generalization sequences"
        to classify gate openings against the hidden events (supplement D.5, Table 2).

Symbols used in shapes: S = sequences, T = actions (predicted steps) per sequence,
D = obs_dim, L = latent_dim. Input t is (o_t, a_t); its prediction is o_{t+1}.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import Tensor

from core.files import file_sha256
from core.worlds import get_world, world_names
from world_models.data import SequenceData

__all__ = [
    "DEFAULT_EVENTS",
    "DEFAULT_WINDOWS",
    "SCHEMA_VERSION",
    "Prediction",
    "autoregressive_inputs",
    "autoregressive_scores",
    "error_by_event_offset",
    "evaluate_model",
    "gate_event_table",
    "predict",
    "relative_latents",
]

SCHEMA_VERSION = 1
DEFAULT_EVENTS = {name: get_world(name).event for name in world_names()}
"""The hidden event gates are scored against per task (the registry's ``event``): control
onset, gate (lever) opening, the gripper grasping the object (both fingers touch it, MuJoCo
contacts), the ball touching a cushion (MuJoCo touch sensors)."""
DEFAULT_WINDOWS = {name: get_world(name).event_window for name in world_names()}
"""(lead, window) of the gate table per task (the registry's ``event_window``): a gate opening
up to ``lead`` inputs before or ``window`` inputs after an event onset counts as a hit. 0 as in
the paper for RRC and Shepherd; Fetch uses +/- 2 inputs: the fingers close over several steps
and the contact flag is a threshold on them, so which input "is" the grasp is uncertain by
about that much. Billiard uses 1 input after: the onset is the input t whose next observation
o_{t+1} comes after the contact; a model may change its latent there (predicting the bounce) or
at input t + 1, the first input that shows the new direction.

Both tables hold the worlds registered when this module was imported; :func:`evaluate_model`
reads the registry itself."""
_EVAL_BATCH = 1024
_ACTIVE_GATE_RATE = 0.01  # a latent dim "is used" if its gate opens in more than 1% of inputs
_LATENT_CHANGE_TOL = 1e-3  # ... or if |h_t - h_0| ever exceeds this in some sequence


class Prediction(NamedTuple):
    """Outputs of a model over a whole split (CPU tensors)."""

    pred_obs: Tensor
    """[S, T, D] predicted o_1 .. o_T."""
    latent: Tensor | None
    """[S, T, L] latent states h_1 .. h_T (None for models without one)."""
    gates: Tensor | None
    """[S, T, L] gate activations Lambda_t (GateL0RD only, else None)."""
    latent0: Tensor | None
    """[S, L] initial latent h_0 (None where the model does not expose it)."""


def autoregressive_inputs(obs: Tensor, pred_obs: Tensor, k: int) -> Tensor:
    """What input t was in an autoregressive run: the real o_t for t < k, else o_hat_t.

    Args:
        obs: [S, T + 1, D] real observations.
        pred_obs: [S, T, D] predictions o_hat_1 .. o_hat_T (``Prediction.pred_obs``).
        k: the model's ``init_steps`` (the first k inputs are always real).

    Returns:
        [S, T, D].
    """
    return torch.cat([obs[:, :k], pred_obs[:, k - 1 : -1]], dim=1)


def relative_latents(pred: Prediction) -> tuple[Tensor, str, int]:
    """Latent states relative to the first one, for plots (supplement Fig. 16, 21).

    Returns:
        (latent [S, T', L], reference, first): h_0 .. h_T - h_0 at steps 0 .. T where the model
        exposes h_0 (``reference`` "h_0", ``first`` 0), else h_1 .. h_T - h_1 at steps 1 .. T.

    Raises:
        ValueError: if the prediction has no latent states.
    """
    if pred.latent is None:
        raise ValueError("relative_latents: the model has no latent state")
    if pred.latent0 is not None:
        latent = torch.cat([pred.latent0.unsqueeze(1), pred.latent], dim=1)  # [S, T + 1, L]
        return latent - latent[:, :1], "h_0", 0
    return pred.latent - pred.latent[:, :1], "h_1", 1


def _initial_latent(model: torch.nn.Module, obs: Tensor, actions: Tensor) -> Tensor | None:
    """h_0 [B, L] in the layout of ``SequenceOutput.latent``, where the model offers it.

    Uses ``model.initial_latent(obs [B, T + 1, D], actions [B, T, act_dim]) -> [B, L]`` if the
    model has that method; otherwise returns None and h_1 stands in for h_0.
    """
    init = getattr(model, "initial_latent", None)
    if init is None:
        return None
    return init(obs, actions)


@torch.no_grad()
def predict(
    model: torch.nn.Module,
    data: SequenceData,
    *,
    teacher_prob: float = 0.0,
    batch_size: int = _EVAL_BATCH,
) -> Prediction:
    """Runs ``model`` over ``data`` in eval mode, in batches, and restores its training flag.

    Args:
        model: a world model (see :mod:`world_models.model`).
        data: the split.
        teacher_prob: 0 for autoregressive rollouts, 1 for filtering on real inputs.
        batch_size: sequences per forward pass (does not change the results).

    Returns:
        The concatenated outputs.
    """
    if teacher_prob not in (0.0, 1.0):
        raise ValueError(
            f"predict: teacher_prob must be 0 or 1 (deterministic), got {teacher_prob}"
        )
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    parts: list[tuple[Tensor, Tensor | None, Tensor | None, Tensor | None]] = []
    try:
        for start in range(0, len(data), batch_size):
            obs = data.obs[start : start + batch_size].to(device)  # [B, T + 1, D]
            actions = data.actions[start : start + batch_size].to(device)  # [B, T, act_dim]
            out = model(obs, actions, teacher_prob=teacher_prob)
            h0 = _initial_latent(model, obs, actions)
            parts.append(
                tuple(
                    None if x is None else x.cpu()
                    for x in (out.pred_obs, out.latent, out.gates, h0)
                )
            )
    finally:
        model.train(was_training)

    def cat(i: int) -> Tensor | None:
        return None if parts[0][i] is None else torch.cat([p[i] for p in parts])

    return Prediction(cat(0), cat(1), cat(2), cat(3))


def _error_stats(pred_obs: Tensor, data: SequenceData, event: str | None = None) -> dict[str, Any]:
    sq_err = (pred_obs.double() - data.obs[:, 1:].double()).pow(2).mean(dim=2)  # [S, T]
    per_seq = sq_err.mean(dim=1)  # [S]
    num = len(per_seq)
    std = per_seq.std().item() if num > 1 else 0.0
    by_event = None
    if event is not None and event in data.events:
        by_event = error_by_event_offset(sq_err, data.event_onsets(event))
    return {
        "num_sequences": num,
        "horizon": data.horizon,
        "mse": per_seq.mean().item(),
        "mse_std": std,
        "mse_ci95": 1.96 * std / math.sqrt(num),
        "mse_per_step": sq_err.mean(dim=0).tolist(),
        "mse_by_event_offset": by_event,
    }


def autoregressive_scores(
    model: torch.nn.Module, data: SequenceData, *, event: str | None = None,
    batch_size: int = _EVAL_BATCH
) -> dict[str, Any]:
    """Fully autoregressive prediction error and gate-open rate on ``data``.

    Returns:
        {num_sequences, horizon, mse (mean over sequences, steps and dims), mse_std (std over
        sequences of the per-sequence MSE), mse_ci95, mse_per_step [T], mse_by_event_offset
        (:func:`error_by_event_offset` against the first onset of ``event``; None without
        one), gate_open_rate (mean of Theta(Lambda) over sequences, steps and dims; None
        without gates)}.
    """
    prediction = predict(model, data, teacher_prob=0.0, batch_size=batch_size)
    scores = _error_stats(prediction.pred_obs, data, event)
    gates = prediction.gates
    scores["gate_open_rate"] = None if gates is None else (gates > 0).double().mean().item()
    return scores


def _rate(count: int, total: int) -> float | None:
    return count / total if total else None


def gate_event_table(gate_open: Tensor, event_onset: Tensor, *, window: int = 0,
                     lead: int = 0) -> dict[str, Any]:
    """Classifies inputs by gate opening and hidden-event onset (supplement Table 2).

    Hits = P(gate open | event), misses = P(gate closed | event), false alarms =
    P(gate open | no event), correct rejections = P(gate closed | no event), pooled over all
    inputs of all sequences. With ``window`` w > 0 an event also counts as hit when a gate opens
    up to w inputs after it, with ``lead`` l > 0 also up to l inputs before it; those inputs
    around an event are left out of the no-event class.

    Args:
        gate_open: [S, T] bool, any latent dim's gate open at input t.
        event_onset: [S, T] bool, the hidden event switches on at input t.
        window: tolerance w in inputs after the onset (0 = same input only, as in the paper).
        lead: tolerance l in inputs before the onset.

    Returns:
        {hits, misses, false_alarms, correct_rejections (rates, None for an empty class),
        counts: {hits, misses, false_alarms, correct_rejections, event, no_event}, window,
        lead}.
    """
    gate_open, event_onset = torch.as_tensor(gate_open).bool(), torch.as_tensor(event_onset).bool()
    if gate_open.shape != event_onset.shape or gate_open.ndim != 2:
        raise ValueError(
            "gate_event_table: gate_open and event_onset must both be [S, T], got "
            f"{tuple(gate_open.shape)} and {tuple(event_onset.shape)}"
        )
    if window < 0 or lead < 0:
        raise ValueError(f"gate_event_table: window and lead must be >= 0, got {window}, {lead}")
    opened_near = gate_open.clone()
    near_event = torch.zeros_like(event_onset)
    for shift in range(1, window + 1):
        opened_near[:, :-shift] |= gate_open[:, shift:]
        near_event[:, shift:] |= event_onset[:, :-shift]
    for shift in range(1, lead + 1):
        opened_near[:, shift:] |= gate_open[:, :-shift]
        near_event[:, :-shift] |= event_onset[:, shift:]
    no_event = ~event_onset & ~near_event
    counts = {
        "hits": int((event_onset & opened_near).sum()),
        "misses": int((event_onset & ~opened_near).sum()),
        "false_alarms": int((no_event & gate_open).sum()),
        "correct_rejections": int((no_event & ~gate_open).sum()),
        "event": int(event_onset.sum()),
        "no_event": int(no_event.sum()),
    }
    return {
        "hits": _rate(counts["hits"], counts["event"]),
        "misses": _rate(counts["misses"], counts["event"]),
        "false_alarms": _rate(counts["false_alarms"], counts["no_event"]),
        "correct_rejections": _rate(counts["correct_rejections"], counts["no_event"]),
        "counts": counts,
        "window": window,
        "lead": lead,
    }


def error_by_event_offset(sq_err: Tensor, event_onset: Tensor) -> dict[str, Any] | None:
    """Prediction error against the time since the first onset of an event in each sequence.

    Args:
        sq_err: [S, T] squared error of the prediction from input t (mean over dims).
        event_onset: [S, T] bool onsets; sequences without one are left out.

    Returns:
        {offsets: [K] t - t_first_onset, mse: [K] mean over sequences at that offset, count: [K]
        sequences with that offset, sequences: number used}, or None if no sequence has the
        event.
    """
    has = event_onset.any(dim=1)
    if not bool(has.any()):
        return None
    err, onset = sq_err[has].double(), event_onset[has].int().argmax(dim=1)  # first onset
    steps = err.shape[1]
    offsets = torch.arange(steps).unsqueeze(0) - onset.unsqueeze(1)  # [S', T]
    # every sequence covers the offsets -onset .. T - 1 - onset, all of which hold 0: their union
    # is the contiguous range lo .. hi
    lo, hi = int(offsets.min()), int(offsets.max())
    index = (offsets - lo).flatten()
    width = hi - lo + 1
    total = torch.zeros(width, dtype=torch.float64).index_add_(0, index, err.flatten())
    count = torch.zeros(width, dtype=torch.long).index_add_(0, index, torch.ones_like(index))
    return {
        "offsets": list(range(lo, hi + 1)),
        "mse": (total / count).tolist(),
        "count": count.tolist(),
        "sequences": int(has.sum()),
    }


def _gate_stats(
    gates: Tensor, data: SequenceData, event: str | None, window: int, lead: int
) -> dict[str, Any]:
    open_dims = gates > 0  # [S, T, L], Theta(Lambda_t)
    open_any = open_dims.any(dim=2)  # [S, T]
    dim_rate = open_dims.double().mean(dim=(0, 1))  # [L]
    per_seq = open_any.sum(dim=1).double()  # [S]
    stats: dict[str, Any] = {
        "teacher_prob": 1.0,
        "open_rate": open_dims.double().mean().item(),
        "openings_per_sequence": per_seq.mean().item(),
        "openings_per_sequence_std": per_seq.std().item() if len(per_seq) > 1 else 0.0,
        "dim_openings_per_sequence": open_dims.sum(dim=(1, 2)).double().mean().item(),
        # dims whose gate opens at least once in a sequence, mean over sequences (Fig. 17)
        "dims_opened_per_sequence": open_dims.any(dim=1).sum(dim=1).double().mean().item(),
        "dim_open_rate": dim_rate.tolist(),
        "dims_gate_active": int((dim_rate > _ACTIVE_GATE_RATE).sum()),
        "event": event,
        "table": None,
    }
    if event is not None and event in data.events:
        stats["table"] = gate_event_table(open_any, data.event_onsets(event), window=window,
                                          lead=lead)
    return stats


def _latent_stats(latent: Tensor, latent0: Tensor | None) -> dict[str, Any]:
    reference = latent[:, 0] if latent0 is None else latent0  # [S, L]
    per_seq = (latent - reference.unsqueeze(1)).abs().amax(dim=1)  # [S, L]
    change = per_seq.amax(dim=0)  # [L]
    return {
        "reference": "h_1" if latent0 is None else "h_0",
        "max_change_per_dim": change.tolist(),
        "dims_changed": int((change > _LATENT_CHANGE_TOL).sum()),
        # dims that change in a sequence, mean over sequences (supplement D.1, Fig. 17)
        "dims_changed_per_sequence": (per_seq > _LATENT_CHANGE_TOL).sum(dim=1).double().mean()
        .item(),
    }


def evaluate_model(
    model: torch.nn.Module,
    splits: dict[str, SequenceData],
    *,
    event: str | None,
    task: str | None = None,
    checkpoint: Path | None = None,
    window: int | None = None,
    lead: int | None = None,
    batch_size: int = _EVAL_BATCH,
) -> dict[str, Any]:
    """Scores a model on named splits; the result is JSON-able.

    Per split: autoregressive prediction error (mean over sequences, steps and dims, its std
    over sequences, 95% interval and the MSE per step) and the autoregressive gate-open rate.
    Under filtering (real inputs at every step, teacher_prob = 1) it adds, for models with
    gates, the Table 2 classification of inputs against the onsets of ``event`` (see
    :func:`gate_event_table`), gate openings per sequence and ``dims_gate_active`` (dims whose
    gate opens in more than 1% of inputs); and for models with a latent state
    ``dims_changed`` (dims whose |h_t - h_0| exceeds 1e-3 at some step of some sequence; h_1
    stands in for h_0 where the model does not expose it, see ``latent.reference``) and
    ``dims_changed_per_sequence`` (the number of such dims per sequence, averaged: Fig. 17;
    GateL0RD also reports ``gates.dims_opened_per_sequence``).

    Args:
        model: the world model.
        splits: split name (e.g. "test", "generalization") -> data.
        event: hidden event for the gate table, e.g. ``DEFAULT_EVENTS[task]``; None skips it.
        task: task name to record.
        checkpoint: checkpoint file the model came from, recorded with its SHA-256.
        window: tolerance in inputs after an onset for gate hits. None: the task's
            ``event_window`` in the registry (0 without a known task, as in the paper).
        lead: tolerance in inputs before an onset for gate hits; None as for ``window``.
        batch_size: sequences per forward pass.

    Returns:
        {schema_version, task, model_type, latent_dim, init_steps, checkpoint, event, window, lead,
        splits: {name: {...}}}.
    """
    config = model.config
    known = task is not None and task in world_names()
    default_lead, default_window = get_world(task).event_window if known else (0, 0)
    window = default_window if window is None else window
    lead = default_lead if lead is None else lead
    result: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "task": task,
        "model_type": config.model_type,
        "latent_dim": config.latent_dim,
        "init_steps": config.init_steps,
        "checkpoint": None,
        "event": event,
        "window": window,
        "lead": lead,
        "splits": {},
    }
    if checkpoint is not None:
        result["checkpoint"] = {"path": str(checkpoint), "sha256": file_sha256(checkpoint)}
    for name, data in splits.items():
        scores = autoregressive_scores(model, data, event=event, batch_size=batch_size)
        filtered = predict(model, data, teacher_prob=1.0, batch_size=batch_size)
        scores["gates"] = None
        scores["latent"] = None
        if filtered.gates is not None:
            scores["gates"] = _gate_stats(filtered.gates, data, event, window, lead)
        if filtered.latent is not None:
            scores["latent"] = _latent_stats(filtered.latent, filtered.latent0)
        result["splits"][name] = scores
    return result
