"""Configuration of the world models (supplement B.1-B.5, C).

One frozen, keyword-only dataclass, :class:`ModelConfig`, describes every model type: the shared
wrapper (f_init, f_pre, recurrent core, f_post) and the options of each core. It round-trips
through plain JSON-able dicts (:meth:`ModelConfig.to_dict`, :meth:`ModelConfig.from_dict`) so a
checkpoint can rebuild its model from the file alone. :func:`default_model_config` gives the
per-world sizes of the supplement, read from the world registry (:mod:`core.worlds`: a world's
``obs_dim``, ``act_dim``, ``model`` and ``model_by_dataset``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from core.worlds import get_world, world_names

MODEL_TYPES = ("gatelord", "lstm", "gru", "elman", "crnn")
"""Every model type (the recurrent cores); the CLI, the sweep and the trainer read this list."""
GATE_TYPES = ("retanh", "sigmoid", "heaviside")
GATE_PENALTIES = ("l0", "l1", "l2")
IMPLS = ("reference", "fused")
_TUPLE_FIELDS = ("init_layers", "pre_layers", "crnn_periods")


def _choice(name: str, value: str, choices: tuple[str, ...], where: str = "ModelConfig") -> None:
    if value not in choices:
        listed = ", ".join(repr(c) for c in choices)
        raise ValueError(f"{where}: {name} must be one of {listed}, got {value!r}")


def _positive_widths(name: str, widths: tuple[int, ...], allow_empty: bool) -> None:
    if not isinstance(widths, tuple) or not all(isinstance(w, int) for w in widths):
        raise ValueError(f"ModelConfig: {name} must be a tuple of ints, got {widths!r}")
    if (not widths and not allow_empty) or any(w < 1 for w in widths):
        raise ValueError(f"ModelConfig: {name} must hold positive widths, got {widths!r}")


@dataclass(frozen=True, kw_only=True)
class ModelConfig:
    """Everything needed to build a :class:`~world_models.model.WorldModel`.

    Raises:
        ValueError: on an unknown choice or an out-of-range size, naming the field.
    """

    model_type: str
    """Recurrent core: "gatelord", "lstm", "gru", "elman" or "crnn" (Clockwork RNN)."""
    obs_dim: int
    """Size of an observation o_t."""
    act_dim: int
    """Size of an action a_t (0: a world without actions, e.g. Billiard Ball)."""
    latent_dim: int = 8
    """Size L of the latent state h_t (per layer for stacked baselines)."""
    init_layers: tuple[int, ...] = (16,)
    """Hidden widths of the tanh MLP f_init; its tanh output layer has the state size."""
    init_steps: int = 1
    """k: f_init sees the first k inputs (o_t, a_t), concatenated; they are always real."""
    use_init: bool = True
    """False: no f_init, h_0 = 0 (ablation C.3)."""
    pre_layers: tuple[int, ...] = (32, 16, 8)
    """Widths of the tanh MLP f_pre; the last one is the input size of the core."""
    num_layers: int = 1
    """GateL0RD: depth of its g- and r-networks (1-3); baselines: number of stacked cells."""
    gate: str = "retanh"
    """GateL0RD gate activation: "retanh", "sigmoid" or "heaviside" (straight-through)."""
    gate_noise_std: float = 0.1
    """Std sigma of the gate noise added to s_t in training mode (0: deterministic gates)."""
    output_gate: bool = True
    """GateL0RD output y = p(.) * o(.); False: y = p(.) only (ablation)."""
    gate_penalty: str = "l0"
    """gate_reg term: "l0" (Theta(Lambda), straight-through), "l1" or "l2" (for sigmoid gates)."""
    residual_scale: float = 0.1
    """c in o_hat_{t+1} = o_t + c * f_post(y_t)."""
    crnn_periods: tuple[int, ...] = (1, 4, 8)
    """Clock periods T_i of the Clockwork RNN modules (one module per period)."""
    impl: str = "fused"
    """"reference" (the readable cell looped in Python; for the baselines PyTorch's cells) or
    "fused" (the fast path on the same parameters: :mod:`world_models.gatel0rd` for GateL0RD,
    :mod:`world_models.fused_rnn` for GRU, LSTM and Elman). The Clockwork RNN has one path."""

    def __post_init__(self) -> None:
        _choice("model_type", self.model_type, MODEL_TYPES)
        _choice("gate", self.gate, GATE_TYPES)
        _choice("gate_penalty", self.gate_penalty, GATE_PENALTIES)
        _choice("impl", self.impl, IMPLS)
        for name in ("obs_dim", "act_dim", "latent_dim", "init_steps"):
            value, low = getattr(self, name), 0 if name == "act_dim" else 1
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                what = "an int >= 0" if low == 0 else "a positive int"
                raise ValueError(f"ModelConfig: {name} must be {what}, got {value!r}")
        if not isinstance(self.num_layers, int) or not 1 <= self.num_layers <= 3:
            raise ValueError(f"ModelConfig: num_layers must be 1, 2 or 3, got {self.num_layers!r}")
        _positive_widths("init_layers", self.init_layers, allow_empty=True)
        _positive_widths("pre_layers", self.pre_layers, allow_empty=False)
        _positive_widths("crnn_periods", self.crnn_periods, allow_empty=False)
        if self.model_type == "crnn" and len(self.crnn_periods) > self.latent_dim:
            raise ValueError(
                f"ModelConfig: crnn needs latent_dim >= {len(self.crnn_periods)} (one unit per "
                f"clock module), got latent_dim={self.latent_dim}"
            )
        if not self.gate_noise_std >= 0.0:
            raise ValueError(f"ModelConfig: gate_noise_std must be >= 0, got {self.gate_noise_std}")
        if not self.residual_scale > 0.0:
            raise ValueError(f"ModelConfig: residual_scale must be > 0, got {self.residual_scale}")

    @property
    def input_size(self) -> int:
        """Size of the core's input x_t, the output of f_pre."""
        return self.pre_layers[-1]

    def to_dict(self) -> dict[str, Any]:
        """Returns the fields as JSON-able values (tuples become lists)."""
        out = dataclasses.asdict(self)
        for name in _TUPLE_FIELDS:
            out[name] = list(out[name])
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Builds a config from :meth:`to_dict` output; unknown keys raise ``ValueError``."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"ModelConfig: unknown keys {unknown}")
        values = dict(data)
        for name in _TUPLE_FIELDS:
            if name in values:
                values[name] = tuple(values[name])
        return cls(**values)


def default_model_config(task: str, model_type: str, dataset: str | None = None,
                         **overrides: Any) -> ModelConfig:
    """Returns the supplement's model sizes for ``task``, with ``overrides`` applied.

    The sizes are the registry's (:func:`core.worlds.get_world`): the world's obs/act sizes and
    ``model`` fields, then its ``model_by_dataset`` fields for ``dataset``.

    Args:
        task: a world of the registry: "rrc" (B.3), "shepherd" (B.4), "fetch" (B.5),
            "billiard" (B.2).
        model_type: one of :data:`MODEL_TYPES`.
        dataset: the dataset name in the training data's ``meta.json`` (e.g. Fetch "grasp" or
            "diverse"); selects the world's sizes for that kind where they differ.
        **overrides: any :class:`ModelConfig` field.

    Returns:
        The config; f_init/f_pre sizes, k and obs/act/latent sizes follow the supplement.

    Raises:
        ValueError: for an unknown task, model type or field.
    """
    _choice("task", task, world_names(), where="default_model_config")
    world = get_world(task)
    fields = {"obs_dim": world.obs_dim, "act_dim": world.act_dim, **world.model,
              **world.model_by_dataset.get(dataset, {}), "model_type": model_type}
    known = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"default_model_config: unknown ModelConfig fields {unknown}")
    fields.update(overrides)
    return ModelConfig(**fields)
