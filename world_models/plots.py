"""Figures of trained world models: latent states, training curves, generalisation over time.

matplotlib is imported inside the functions and drawn with the Agg canvas on a bare
``Figure`` (no pyplot, so no global backend is touched); every function writes one PNG and
returns its path.

Symbols used in shapes: S = sequences, T = actions per sequence, L = latent_dim. Input t
(o_t, a_t) produces the latent h_{t+1}; in the latent plots an event that switches on between
o_t and o_{t+1} and a gate that opens at input t are both drawn at step t + 1.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from world_models.data import SequenceData
from world_models.evaluate import autoregressive_inputs, predict, relative_latents

__all__ = [
    "example_sequences",
    "plot_generalization_vs_time",
    "plot_latents",
    "plot_latents_by_model",
    "plot_trajectory",
    "plot_training_curves",
]

_DPI = 100
_GRID_POINTS = 200


def _figure(rows: int, cols: int, width: float, height: float) -> tuple[Any, np.ndarray]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * cols, height * rows), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, axes


def _save(fig: Any, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def example_sequences(task: str, data: SequenceData, event: str) -> list[int]:
    """Example sequences for latent plots and recordings (``gatelord evaluate --plots``).

    Billiard: up to 4 with two or more collisions that stay on the table, then one without a
    collision; other tasks: two with ``event`` on at the end, one without.
    """
    if task == "billiard":
        onsets = data.event_onsets("collision").sum(dim=1)
        on_table = ~data.event("pocketed")[:, -1]
        busy = ((onsets >= 2) & on_table).nonzero().flatten()[:4].tolist()
        quiet = ((onsets == 0) & on_table).nonzero().flatten()[:1].tolist()
        return (busy + quiet) or [0]
    onset = data.event(event)[:, -1].nonzero().flatten()[:2].tolist()
    quiet = (~data.event(event)[:, -1]).nonzero().flatten()[:1].tolist()
    return (onset + quiet) or [0]


def _latent_panel(ax: Any, pred: Any, row: int, onsets: torch.Tensor | None,
                  title: str) -> None:
    """h_t - h_0 per dim of sequence ``row`` of ``pred``: gate openings as dots, onsets dashed."""
    latent, reference, first = relative_latents(pred)
    values = latent[row].numpy()  # [T', L]
    steps = np.arange(first, first + values.shape[0])
    for dim in range(values.shape[1]):
        (line,) = ax.plot(steps, values[:, dim], lw=1.2, label=f"h{dim}")
        if pred.gates is not None:
            opened = np.flatnonzero(pred.gates[row, :, dim].numpy() > 0) + 1  # steps
            ax.plot(opened, values[opened - first, dim], "o", ms=3, color=line.get_color())
    if onsets is not None:
        for step in np.flatnonzero(onsets[row].numpy()) + 1:
            ax.axvline(step, color="k", ls="--", lw=1.0)
    ax.set_ylabel(f"h_t - {reference}")
    ax.set_title(title, fontsize=9)


def _onsets(data: SequenceData, event: str | None) -> torch.Tensor | None:
    return data.event_onsets(event) if event is not None and event in data.events else None


def plot_latents(
    model: torch.nn.Module,
    data: SequenceData,
    indices: Sequence[int],
    path: Path,
    *,
    event: str | None = None,
    teacher_prob: float = 1.0,
) -> Path:
    """Plots h_t - h_0 per latent dim over time for example sequences (supplement Fig. 16/21).

    One panel per sequence. Onsets of the hidden ``event`` are dashed vertical lines; for
    GateL0RD, steps at which a dim's gate opened (Theta(Lambda) = 1) are dots on its curve.
    Where the model does not expose h_0 (``initial_latent``), h_1 is the reference.

    Args:
        model: a world model with a latent state.
        data: split holding the sequences.
        indices: which sequences to plot.
        path: PNG to write.
        event: event name to mark (e.g. "controlled"), or None.
        teacher_prob: 1 to filter real inputs (default), 0 for autoregressive rollouts.

    Returns:
        ``path``.

    Raises:
        ValueError: if the model has no latent state or ``indices`` is empty.
    """
    indices = [int(i) for i in indices]
    if not indices:
        raise ValueError("plot_latents: indices must name at least one sequence")
    subset = data.subset(indices)
    pred = predict(model, subset, teacher_prob=teacher_prob)
    if pred.latent is None:
        raise ValueError(
            f"plot_latents: model type {model.config.model_type!r} has no latent state"
        )
    onsets = _onsets(subset, event)
    fig, axes = _figure(len(indices), 1, 7.0, 2.2)
    for row, seq in enumerate(indices):
        _latent_panel(axes[row, 0], pred, row, onsets,
                      f"{model.config.model_type}, sequence {seq}")
    axes[-1, 0].set_xlabel("time step t (dashed: event onset, dots: gate open)")
    axes[0, 0].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save(fig, path)


def plot_latents_by_model(
    models: dict[str, torch.nn.Module], data: SequenceData, index: int, path: Path, *,
    event: str | None = None,
) -> Path:
    """Plots h_t - h_0 of one sequence under filtering, one panel per model (Fig. 16b, 16d).

    Args:
        models: label -> world model with a latent state.
        data: split holding the sequence.
        index: which sequence.
        path: PNG to write.
        event: event name to mark (e.g. "collision"), or None.

    Returns:
        ``path``.
    """
    seq = data.subset([int(index)])
    onsets = _onsets(seq, event)
    fig, axes = _figure(len(models), 1, 7.5, 1.9)
    for ax, (label, model) in zip(axes[:, 0], models.items(), strict=True):
        _latent_panel(ax, predict(model, seq, teacher_prob=1.0), 0, onsets, label)
    axes[-1, 0].set_xlabel(f"time step (sequence {index}; dashed: {event} onset, dots: gate "
                           "open)")
    return _save(fig, path)


def plot_trajectory(
    models: dict[str, torch.nn.Module], data: SequenceData, index: int, path: Path
) -> Path:
    """Predicted against real 2D trajectory of one sequence (supplement Fig. 16a, 16c).

    One panel per model: the real positions (grey), the k real inputs the model is given (blue),
    its autoregressive predictions (red, darker with time) and, for GateL0RD, a black ring
    around every input at which at least one gate opened. Observation units, the box [-1, 1]^2
    drawn as the table edge. For observations of size 2 (Billiard Ball).

    Args:
        models: label -> world model with ``obs_dim`` 2.
        data: split holding the sequence.
        index: which sequence.
        path: PNG to write.

    Returns:
        ``path``.

    Raises:
        ValueError: for an empty ``models`` or observations not of size 2.
    """
    if not models or data.obs.shape[-1] != 2:
        raise ValueError(f"plot_trajectory: needs models and 2D observations, got "
                         f"{len(models)} models, obs size {data.obs.shape[-1]}")
    seq = data.subset([int(index)])
    real = seq.obs[0].numpy()  # [T + 1, 2]
    fig, axes = _figure(1, len(models), 4.6, 2.8)
    for ax, (label, model) in zip(axes[0], models.items(), strict=True):
        k = model.config.init_steps
        pred = predict(model, seq, teacher_prob=0.0)
        guess = pred.pred_obs[0].numpy()  # [T, 2]: o_hat_1 .. o_hat_T
        inputs = autoregressive_inputs(seq.obs, pred.pred_obs, k)[0].numpy()  # [T, 2]
        ax.add_patch(_rectangle((-1.0, -1.0), 2.0, 2.0))
        ax.plot(real[:, 0], real[:, 1], "o-", color="0.6", ms=3, lw=0.8, label="real")
        shade = np.linspace(0.3, 1.0, len(guess))
        ax.scatter(guess[:, 0], guess[:, 1], s=12, c=shade, cmap="Reds", vmin=0, vmax=1,
                   label="predicted", zorder=3)
        ax.plot(real[:k, 0], real[:k, 1], "o", color="tab:blue", ms=5, label="given", zorder=4)
        if pred.gates is not None:
            opened = (pred.gates[0] > 0).any(dim=1).numpy()  # [T] per input
            ax.scatter(inputs[opened, 0], inputs[opened, 1], s=60, facecolors="none",
                       edgecolors="k", lw=1.0, label="gate open", zorder=5)
        ax.set_xlim(-1.08, 1.08)
        ax.set_ylim(-1.08, 1.08)
        ax.set_title(f"{label}, sequence {index}", fontsize=9)
    axes[0, -1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save(fig, path)


def _rectangle(corner: tuple[float, float], width: float, height: float) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle(corner, width, height, fill=False, color="0.3", lw=1.5)


_X_LABELS = {"train_s": "training time [s]", "wall_s": "wall-clock time [s]", "epoch": "epoch"}


def _series(history: Sequence[dict[str, Any]], x_key: str, y_key: str) -> tuple[np.ndarray, ...]:
    pairs = [(h[x_key], h[y_key]) for h in history if h.get(y_key) is not None]
    if not pairs:
        return np.empty(0), np.empty(0)
    x, y = zip(*pairs, strict=True)
    return np.asarray(x, dtype=float), np.asarray(y, dtype=float)


def plot_training_curves(history: Sequence[dict[str, Any]], path: Path) -> Path:
    """Plots validation/generalisation MSE, gate-open rate and teacher probability per epoch.

    Args:
        history: :func:`world_models.train.train` records (``TrainResult.history`` or the lines
            of ``metrics.jsonl``).
        path: PNG to write.

    Returns:
        ``path``.
    """
    fig, axes = _figure(2, 2, 4.5, 3.0)
    panels = [
        (axes[0, 0], ["train_mse", "val_mse"], "MSE (autoregressive for val)", True),
        (axes[0, 1], ["gen_mse"], "generalisation MSE", True),
        (axes[1, 0], ["gate_open_rate"], "gate-open rate (val)", False),
        (axes[1, 1], ["teacher_prob"], "teacher-forcing probability p_i", False),
    ]
    for ax, keys, title, log in panels:
        drawn = False
        for key in keys:
            x, y = _series(history, "epoch", key)
            if len(x):
                ax.plot(x, y, marker=".", label=key)
                drawn = True
        if drawn and log and all((_series(history, "epoch", k)[1] > 0).all() for k in keys):
            ax.set_yscale("log")
        if not drawn:
            ax.text(0.5, 0.5, "not recorded", ha="center", va="center", transform=ax.transAxes)
        elif len(keys) > 1:
            ax.legend(fontsize=8)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("epoch")
    return _save(fig, path)


def plot_generalization_vs_time(
    histories: dict[str, list[Sequence[dict[str, Any]]]],
    path: Path,
    *,
    metric: str = "gen_mse",
    time_key: str = "train_s",
) -> Path:
    """Plots a metric against training time: mean over seeds with a +-1 std band per label.

    Each seed's curve is linearly interpolated onto a common time grid spanning the times all
    seeds of the label reached; the y axis is logarithmic.

    Args:
        histories: label (e.g. "gatel0rd") -> one training history per seed.
        path: PNG to write.
        metric: history key to plot ("gen_mse" or "val_mse").
        time_key: history key of the x axis: "train_s" (training only), "wall_s" (training
            plus evaluation) or "epoch" (independent of the machine's load).

    Returns:
        ``path``.

    Raises:
        ValueError: if no history records ``metric``.
    """
    fig, axes = _figure(1, 1, 6.0, 4.0)
    ax = axes[0, 0]
    drawn = 0
    for label, runs in histories.items():
        curves = [c for c in (_series(run, time_key, metric) for run in runs) if len(c[0])]
        if not curves:
            continue
        start = max(x[0] for x, _ in curves)
        stop = min(x[-1] for x, _ in curves)
        if stop <= start:
            start, stop = min(x[0] for x, _ in curves), max(x[-1] for x, _ in curves)
        grid = np.linspace(start, stop, _GRID_POINTS)
        values = np.stack([np.interp(grid, x, y) for x, y in curves])  # [seeds, grid]
        mean, std = values.mean(axis=0), values.std(axis=0)
        (line,) = ax.plot(grid, mean, label=f"{label} (n={len(curves)})")
        if len(curves) > 1:
            low = np.maximum(mean - std, mean * 1e-3)
            ax.fill_between(grid, low, mean + std, color=line.get_color(), alpha=0.25)
        drawn += 1
    if not drawn:
        raise ValueError(f"plot_generalization_vs_time: no history records {metric!r}")
    ax.set_yscale("log")
    ax.set_xlabel(_X_LABELS.get(time_key, time_key))
    ax.set_ylabel(metric)
    ax.legend(fontsize=8)
    return _save(fig, path)
