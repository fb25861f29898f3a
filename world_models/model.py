"""The shared world-model wrapper: f_init -> f_pre -> recurrent core -> f_post.

Symbols: B = batch of sequences, T = time steps, N = candidates (planner population),
H = horizon, D = obs_dim, A = act_dim, L = latent size, S = flat state size of the core,
k = ``init_steps``.

Every model type has the same signatures (:meth:`WorldModel.forward` for training,
:meth:`WorldModel.observe` and :meth:`WorldModel.rollout` for planning), so no caller branches on
the model type. Public tensors are batch-first; the loops run time-major, and the transpose
happens once at each public boundary.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import NamedTuple

import torch
from torch import Tensor, nn

from world_models import fused_rnn
from world_models.cell import mean_gate_penalty
from world_models.config import MODEL_TYPES, ModelConfig
from world_models.fused_rnn import FUSED_KINDS
from world_models.gatel0rd import GateL0RDCore, fused_unroll
from world_models.heads import apply_f_post, make_f_init, make_f_post, make_f_pre
from world_models.rnn import CellStack, RecurrentCore

__all__ = ["MODEL_TYPES", "ModelState", "Rollout", "SequenceOutput", "WorldModel", "build_model"]


class SequenceOutput(NamedTuple):
    """Result of :meth:`WorldModel.forward`."""

    pred_obs: Tensor
    """``[B, T, D]`` predicted o_hat_1 .. o_hat_T."""
    latent: Tensor | None
    """``[B, T, L]`` latent h_1 .. h_T (stacked baselines: all layers concatenated, see
    :class:`~world_models.rnn.CellStack`; LSTM: the cell state)."""
    gates: Tensor | None
    """``[B, T, L]`` gate activations Lambda_1 .. Lambda_T (GateL0RD only, else ``None``)."""
    gate_reg: Tensor
    """Scalar mean of Theta(Lambda) (or |Lambda|, Lambda^2) over time, batch and latent units,
    straight-through gradient; a 0.0 tensor for the baselines."""


class Rollout(NamedTuple):
    """Result of :meth:`WorldModel.rollout`."""

    obs: Tensor
    """``[N, H, D]`` predicted o_{t+1} .. o_{t+H}."""
    latent: Tensor | None
    """``[N, H, L]`` latent states after each step."""
    gates: Tensor | None
    """``[N, H, L]`` gate activations (GateL0RD only, else ``None``)."""


class ModelState(NamedTuple):
    """What :meth:`WorldModel.observe` inferred from a real history of T steps.

    With T >= k, ``h`` holds the core's flat state after consuming x_0 .. x_{T-1}. With T < k the
    f_init window is still open: ``h`` is ``None`` and the real history is kept, so that
    :meth:`WorldModel.rollout` can complete the window with each candidate's own actions and,
    for observations not seen yet, the last real observation repeated.
    """

    h: Tensor | None
    """``[1 or N, S]`` flat core state, or ``None`` while T < k."""
    t: int
    """T, the number of real inputs consumed (the Clockwork RNN's clock)."""
    obs_window: Tensor | None
    """``[1 or N, T + 1, D]`` real observations while T < k, else ``None``."""
    act_window: Tensor | None
    """``[1 or N, T, A]`` real actions while T < k, else ``None``."""


def _build_core(config: ModelConfig) -> RecurrentCore:
    if config.model_type == "gatelord":
        return GateL0RDCore(config.input_size, config.latent_dim, gate_layers=config.num_layers,
                            gate_noise_std=config.gate_noise_std, gate=config.gate,
                            output_gate=config.output_gate)
    return CellStack(config.model_type, config.input_size, config.latent_dim,
                     num_layers=config.num_layers, crnn_periods=config.crnn_periods)


def _check(where: str, name: str, x: Tensor, expected: str, ok: bool) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"WorldModel.{where}: {name} must be a Tensor, got {type(x).__name__}")
    if not ok:
        raise ValueError(f"WorldModel.{where}: {name} must be {expected}, got {tuple(x.shape)}")


def check_rollout_inputs(cfg: ModelConfig, o_t: Tensor, action_seqs: Tensor) -> int:
    """Checks the shapes of a rollout's ``o_t`` and ``action_seqs``; returns N.

    Raises:
        TypeError, ValueError: naming the argument, the expected and the given shape.
    """
    _check("rollout", "action_seqs", action_seqs, f"[N, H, act_dim={cfg.act_dim}]",
           action_seqs.ndim == 3 and action_seqs.shape[2] == cfg.act_dim
           and action_seqs.shape[1] >= 1)
    n = action_seqs.shape[0]
    _check("rollout", "o_t", o_t, f"[obs_dim={cfg.obs_dim}] or [N={n}, obs_dim]",
           o_t.shape[-1:] == (cfg.obs_dim,) and (o_t.ndim == 1 or (
               o_t.ndim == 2 and o_t.shape[0] in (1, n))))
    return n


class WorldModel(nn.Module):
    """A recurrent world model: f_init, f_pre (tanh MLP), a recurrent core, f_post (linear).

    For input x_t = (o_t, a_t) the model predicts o_hat_{t+1} = o_t + c * f_post(y_t), where o_t
    is the observation fed at step t (real or the model's own earlier prediction), y_t the
    core's output for f_pre(x_t) and c = ``residual_scale``. h_0 = f_init(x_0, .., x_{k-1}) from
    real inputs (zeros without f_init).

    Args:
        config: the model's :class:`~world_models.config.ModelConfig`.

    Attributes:
        config: the config.
        core: the recurrent core (:class:`~world_models.gatel0rd.GateL0RDCore` or
            :class:`~world_models.rnn.CellStack`).
        f_init: ``[B, k * (D + A)] -> [B, S]`` or ``None``; f_pre: ``[B, D + A] -> [B, I]``;
        f_post: ``[B, O] -> [B, D]``.
        fast_tanh: False (default); True makes :meth:`rollout` and :meth:`predict_obs` compute
            the tanh of their time loop with :func:`~world_models.fused_steps.fast_tanh_`
            (float32 on the CPU, the fused paths only: :attr:`has_fast_tanh`), a rational
            approximation within 4.1e-7 of tanh whose ReTanh gate opens exactly where the
            pre-activation is positive. Training, ``forward`` and ``observe`` always use the
            exact tanh; it is not part of the config or the checkpoint.
    """

    fast_tanh: bool = False  # a class default: also for models pickled before it existed

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        if not isinstance(config, ModelConfig):
            raise TypeError(f"WorldModel: config must be a ModelConfig, got {type(config)}")
        self.config = config
        self.core = _build_core(config)
        d, a = config.obs_dim, config.act_dim
        self.f_init = (make_f_init(d, a, config.init_steps, config.init_layers,
                                   self.core.state_size) if config.use_init else None)
        self.f_pre = make_f_pre(d, a, config.pre_layers)
        self.f_post = make_f_post(self.core.output_size, d)

    @property
    def has_fast_tanh(self) -> bool:
        """Whether :attr:`fast_tanh` applies: a fused rollout (GateL0RD, GRU, LSTM, Elman)."""
        return self.config.impl == "fused" and (
            isinstance(self.core, GateL0RDCore) or self.core.kind in FUSED_KINDS)

    @property
    def has_gates(self) -> bool:
        """Whether the core reports gate activations (GateL0RD)."""
        return self.config.model_type == "gatelord"

    # ------------------------------------------------------------------ training
    def forward(self, obs: Tensor, actions: Tensor, *, teacher_prob: float = 1.0,
                generator: torch.Generator | None = None) -> SequenceOutput:
        """Predicts o_1 .. o_T of each sequence with scheduled sampling.

        Args:
            obs: ``[B, T + 1, D]`` real observations o_0 .. o_T.
            actions: ``[B, T, A]`` actions a_0 .. a_{T-1}; T >= k.
            teacher_prob: probability that an input at t >= k uses the real o_t instead of the
                model's previous prediction (drawn per sequence and step); 0 is fully
                autoregressive. The first k inputs are always real.
            generator: source of the sampling draws and, in training mode, the gate noise
                (drawn for all steps before the loop, in this order).

        Returns:
            A :class:`SequenceOutput`.
        """
        cfg = self.config
        k, d = cfg.init_steps, cfg.obs_dim
        _check("forward", "actions", actions, f"[B, T, act_dim={cfg.act_dim}] with T >= k={k}",
               actions.ndim == 3 and actions.shape[2] == cfg.act_dim and actions.shape[1] >= k)
        b, steps = actions.shape[:2]
        _check("forward", "obs", obs, f"[B={b}, T+1={steps + 1}, obs_dim={d}]",
               tuple(obs.shape) == (b, steps + 1, d))
        if not 0.0 <= teacher_prob <= 1.0:
            raise ValueError(f"WorldModel.forward: teacher_prob must be in [0, 1], "
                             f"got {teacher_prob}")
        obs_tm, act_tm = obs.transpose(0, 1), actions.transpose(0, 1)  # time-major from here
        own = self._draw_own(teacher_prob, steps, b, obs, generator)
        noise = None
        if self.training and self.core.noise_size and cfg.gate_noise_std > 0:
            noise = torch.randn((steps, b, self.core.noise_size), generator=generator,
                                dtype=obs.dtype, device=obs.device).mul_(cfg.gate_noise_std)
        h0 = self._initial_state(obs[:, :k], actions[:, :k])
        pred, latent, gates, _ = self._unroll(h0, obs_tm[:steps], act_tm, own, 0, noise)
        if gates is None:
            gate_reg = obs.new_zeros(())
        else:  # the mean over the contiguous time-major tensor, then back to batch-first
            gate_reg = mean_gate_penalty(gates, cfg.gate_penalty)
            gates = gates.transpose(0, 1)
        return SequenceOutput(pred.transpose(0, 1), latent.transpose(0, 1), gates, gate_reg)

    def initial_latent(self, obs: Tensor, actions: Tensor) -> Tensor:
        """h_0 ``[B, L]`` from f_init on the first k real inputs, in the layout of ``latent``.

        Args:
            obs: ``[B, T + 1, D]`` as for :meth:`forward` (only the first k steps are read).
            actions: ``[B, T, A]``.
        """
        cfg = self.config
        k = cfg.init_steps
        _check("initial_latent", "actions", actions, f"[B, T >= k={k}, act_dim={cfg.act_dim}]",
               actions.ndim == 3 and actions.shape[2] == cfg.act_dim and actions.shape[1] >= k)
        _check("initial_latent", "obs", obs, f"[B={actions.shape[0]}, T+1, obs_dim={cfg.obs_dim}]",
               obs.ndim == 3 and obs.shape[0] == actions.shape[0] and obs.shape[1] >= k
               and obs.shape[2] == cfg.obs_dim)
        return self.core.latent_of(self._initial_state(obs[:, :k], actions[:, :k]))

    def _draw_own(self, teacher_prob: float, steps: int, b: int, like: Tensor,
                  generator: torch.Generator | None) -> Tensor | bool | None:
        """Where to feed the own prediction: ``None``, ``True`` (after step 0) or ``[T, B, 1]``."""
        k = self.config.init_steps
        if teacher_prob >= 1.0 or steps <= k:
            return None
        if teacher_prob <= 0.0 and k == 1:
            return True
        if teacher_prob <= 0.0:
            own = torch.ones((steps, b, 1), dtype=torch.bool, device=like.device)
        else:
            draws = torch.rand((steps, b, 1), generator=generator, device=like.device)
            own = draws >= teacher_prob
        own[:k] = False
        return own

    def _initial_state(self, obs_k: Tensor, act_k: Tensor) -> Tensor:
        """h_0 ``[B, S]`` from the first k inputs ``[B, k, D]``, ``[B, k, A]``."""
        if self.f_init is None:
            return obs_k.new_zeros(obs_k.shape[0], self.core.state_size)
        return self.f_init(torch.cat([obs_k, act_k], dim=-1).flatten(1))  # [B, k * (D + A)]

    def _unroll(self, h0: Tensor, obs: Tensor, act: Tensor, own: Tensor | bool | None, t0: int,
                noise: Tensor | None,
                fast_tanh: bool = False) -> tuple[Tensor, Tensor, Tensor | None, Tensor]:
        """Time-major unroll; returns pred, latent, gates ``[T, B, *]`` and the last flat state.

        ``obs`` ``[T, B, D]`` are the real observations (only ``obs[0]`` when ``own is True``),
        ``own`` is as in :func:`~world_models.gatel0rd.fused_unroll`, t0 the clock at step 0;
        ``fast_tanh`` goes to the fused paths (without gradients only).
        """
        cfg, core = self.config, self.core
        if cfg.impl == "fused" and isinstance(core, GateL0RDCore):
            pred, latent, gates = fused_unroll(core, self.f_pre, self.f_post, cfg.residual_scale,
                                               h0, obs, act, own, noise, fast_tanh=fast_tanh)
            return pred, latent, gates, latent[-1]
        if cfg.impl == "fused" and core.kind in FUSED_KINDS:
            pred, latent, last = fused_rnn.fused_unroll(core, self.f_pre, self.f_post,
                                                        cfg.residual_scale, h0, obs, act, own,
                                                        fast_tanh)
            return pred, latent, None, last
        state = core.split_state(h0)
        x_all = self.f_pre(torch.cat([obs, act], dim=-1)) if own is None else None  # [T, B, I]
        preds, latents, gates = [], [], []
        o_hat = None
        for t in range(act.shape[0]):
            if t == 0 or own is None:
                o_in = obs[t]
            elif own is True:
                o_in = o_hat
            else:
                o_in = torch.where(own[t], o_hat, obs[t])
            x = x_all[t] if x_all is not None else self.f_pre(torch.cat([o_in, act[t]], dim=-1))
            step = core.step(x, state, t0 + t, None if noise is None else noise[t])
            state = step.state
            o_hat = apply_f_post(self.f_post, o_in, step.y, cfg.residual_scale)
            preds.append(o_hat)
            latents.append(step.latent)
            gates.append(step.gate)
        gate_seq = torch.stack(gates) if gates[0] is not None else None
        return torch.stack(preds), torch.stack(latents), gate_seq, core.join_state(state)

    # ------------------------------------------------------------------ planning
    @contextlib.contextmanager
    def _eval_semantics(self) -> Iterator[None]:
        """Eval mode (no gate noise) for the duration, whatever the caller's mode."""
        if not any(module.training for module in self.modules()):  # eval mode already
            yield
            return
        was_training = self.training
        self.train(False)
        try:
            yield
        finally:
            self.train(was_training)

    def observe(self, obs_hist: Tensor, act_hist: Tensor) -> ModelState:
        """Filters a real history: h_0 = f_init(first k inputs), then x_0 .. x_{T-1}.

        Args:
            obs_hist: ``[T + 1, D]`` real observations o_0 .. o_T.
            act_hist: ``[T, A]`` real actions a_0 .. a_{T-1} (T = 0 allowed).

        Returns:
            The :class:`ModelState` after T inputs; ``rollout(o_T, seqs, state)`` continues with
            x_T = (o_T, a_T). With T < k it keeps the history (see :class:`ModelState`).
        """
        cfg = self.config
        _check("observe", "act_hist", act_hist, f"[T, act_dim={cfg.act_dim}]",
               act_hist.ndim == 2 and act_hist.shape[1] == cfg.act_dim)
        steps, k = act_hist.shape[0], cfg.init_steps
        _check("observe", "obs_hist", obs_hist, f"[T+1={steps + 1}, obs_dim={cfg.obs_dim}]",
               tuple(obs_hist.shape) == (steps + 1, cfg.obs_dim))
        if steps < k:
            return ModelState(None, steps, obs_hist[None].detach().clone(),
                              act_hist[None].detach().clone())
        with torch.no_grad(), self._eval_semantics():
            h0 = self._initial_state(obs_hist[None, :k], act_hist[None, :k])
            *_, h = self._unroll(h0, obs_hist[:steps, None], act_hist[:, None], None, 0, None)
        return ModelState(h.clone(), steps, None, None)

    def rollout(self, o_t: Tensor, action_seqs: Tensor,
                state: ModelState | None = None) -> Rollout:
        """Predicts H steps for N candidate action sequences in one batched pass per step.

        Runs without gradients and without gate noise (eval semantics, whatever the mode);
        with :attr:`fast_tanh` on the fast tanh.

        Args:
            o_t: ``[D]`` or ``[N, D]`` current observation.
            action_seqs: ``[N, H, A]`` candidate actions a_t .. a_{t+H-1}.
            state: from :meth:`observe` on the history up to o_t (``[1, S]`` broadcasts over N);
                ``None`` means episode start, i.e. ``observe(o_t[None], empty)``.

        Returns:
            A :class:`Rollout` with ``obs`` ``[N, H, D]`` = o_hat_{t+1} .. o_hat_{t+H}.
        """
        return self._rollout(o_t, action_seqs, state, latents=True)

    def predict_obs(self, o_t: Tensor, action_seqs: Tensor,
                    state: ModelState | None = None) -> Tensor:
        """``rollout(o_t, action_seqs, state).obs``, ``[N, H, D]``: the same numbers.

        The fused GateL0RD path then makes no copies of the latent states and gates (the
        planner's cost reads only the observations).
        """
        return self._rollout(o_t, action_seqs, state, latents=False).obs

    def _rollout(self, o_t: Tensor, action_seqs: Tensor, state: ModelState | None,
                 latents: bool) -> Rollout:
        cfg = self.config
        n = check_rollout_inputs(cfg, o_t, action_seqs)
        o_t = o_t.reshape(-1, cfg.obs_dim).expand(n, -1)  # [N, D]
        if state is None:
            state = ModelState(None, 0, o_t[:, None], o_t.new_zeros(n, 0, cfg.act_dim))
        if state.h is not None:
            _check("rollout", "state.h", state.h, f"[1 or N={n}, {self.core.state_size}]",
                   state.h.ndim == 2 and state.h.shape[0] in (1, n))
        fused_gatelord = cfg.impl == "fused" and isinstance(self.core, GateL0RDCore)
        with self._eval_semantics():
            with torch.inference_mode():
                h = state.h.expand(n, -1) if state.h is not None else self._open_window(
                    state, action_seqs)
                if not fused_gatelord:
                    pred, latent, gates, _ = self._unroll(
                        h, o_t[None], action_seqs.transpose(0, 1), True, state.t, None,
                        self.fast_tanh)
            if fused_gatelord:  # one batch-first copy of each output out of the workspace
                with torch.no_grad():
                    return Rollout(*fused_unroll(self.core, self.f_pre, self.f_post,
                                                 cfg.residual_scale, h, o_t[None],
                                                 action_seqs.transpose(0, 1), True, None,
                                                 batch_first=True, latents=latents,
                                                 fast_tanh=self.fast_tanh))
        def batch_first(x: Tensor | None) -> Tensor | None:
            return None if x is None else x.transpose(0, 1).clone(
                memory_format=torch.contiguous_format)
        return Rollout(batch_first(pred), batch_first(latent), batch_first(gates))

    def _open_window(self, state: ModelState, action_seqs: Tensor) -> Tensor:
        """The state ``[N, S]`` after the T < k real inputs of ``state`` (:class:`ModelState`)."""
        k, n = self.config.init_steps, action_seqs.shape[0]
        obs_w, act_w = state.obs_window, state.act_window  # [M, T + 1, D], [M, T, A]
        if obs_w.shape[0] not in (1, n) or act_w.shape[0] != obs_w.shape[0]:
            raise ValueError(f"WorldModel.rollout: state holds {obs_w.shape[0]} histories, "
                             f"expected 1 or N={n}")
        steps = state.t
        unseen = obs_w[:, -1:].expand(-1, k - steps - 1, -1)  # last real observation repeated
        obs_k = torch.cat([obs_w, unseen], dim=1).expand(n, -1, -1)  # [N, k, D]
        own_acts = action_seqs[:, : k - steps]
        if own_acts.shape[1] < k - steps:  # horizon shorter than the window: repeat the last one
            pad = own_acts[:, -1:].expand(-1, k - steps - own_acts.shape[1], -1)
            own_acts = torch.cat([own_acts, pad], dim=1)
        act_k = torch.cat([act_w.expand(n, -1, -1), own_acts], dim=1)  # [N, k, A]
        h = self._initial_state(obs_k, act_k)
        if steps > 0:
            obs_real = obs_w[:, :steps].transpose(0, 1).expand(-1, n, -1)  # [T, N, D]
            act_real = act_w.transpose(0, 1).expand(-1, n, -1)
            *_, h = self._unroll(h, obs_real, act_real, None, 0, None)
        return h


def build_model(config: ModelConfig) -> WorldModel:
    """Builds the :class:`WorldModel` that ``config`` describes (initialised, training mode)."""
    return WorldModel(config)
