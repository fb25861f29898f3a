"""Feed-forward parts of the shared wrapper: f_init, f_pre and f_post.

Symbols: B = batch, k = ``init_steps``, D = obs_dim, A = act_dim, S = state size of the
recurrent core (f_init's output), O = output size of the core.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn


class TanhMLP(nn.Sequential):
    """``Linear -> tanh`` for every width, the last layer included.

    Args:
        in_features: input size.
        widths: output size of each layer, in order (at least one).
    """

    def __init__(self, in_features: int, widths: Sequence[int]) -> None:
        if not widths:
            raise ValueError("TanhMLP: widths must hold at least one layer width")
        layers: list[nn.Module] = []
        for width in widths:
            layers += [nn.Linear(in_features, width), nn.Tanh()]
            in_features = width
        super().__init__(*layers)

    @property
    def linears(self) -> list[nn.Linear]:
        """The ``nn.Linear`` layers, in order (the fast path reads their weights)."""
        return [m for m in self if isinstance(m, nn.Linear)]

    @property
    def out_features(self) -> int:
        """Size of the output."""
        return self.linears[-1].out_features


def make_f_init(obs_dim: int, act_dim: int, init_steps: int, hidden: Sequence[int],
                state_size: int) -> TanhMLP:
    """f_init: ``[B, k * (D + A)] -> [B, S]``, tanh hidden layers and a tanh output layer.

    The input is the first k inputs (o_t, a_t) concatenated in time order. The tanh output keeps
    h_0 in [-1, 1], the range of every later GateL0RD latent state.
    """
    return TanhMLP(init_steps * (obs_dim + act_dim), [*hidden, state_size])


def make_f_pre(obs_dim: int, act_dim: int, widths: Sequence[int]) -> TanhMLP:
    """f_pre: ``[B, D + A] -> [B, widths[-1]]``, a tanh MLP on the input (o_t, a_t)."""
    return TanhMLP(obs_dim + act_dim, widths)


def make_f_post(output_size: int, obs_dim: int) -> nn.Linear:
    """f_post: ``[B, O] -> [B, D]``, a single linear read-out."""
    return nn.Linear(output_size, obs_dim)


def apply_f_post(f_post: nn.Linear, obs_in: Tensor, y: Tensor, scale: float) -> Tensor:
    """Residual prediction o_hat_{t+1} = o_t + c * f_post(y_t) with c = ``scale``."""
    return obs_in + scale * f_post(y)
