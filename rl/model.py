"""The recurrent actor-critic of the MiniGrid experiments, with a pluggable recurrent cell.

Symbols: B = batch, E = embedding size (64 for the 7x7 view), H = ``hidden_size``, M = memory
size (2H for the LSTM: ``cat(h, c)``; H for the GRU and GateL0RD: h), A = number of actions.

The architecture is rl-starter-files' ``ACModel`` (lcswillems/rl-starter-files, the one the
GateL0RD paper's reinforcement-learning experiments start from): the 7x7x3 egocentric view as raw
integer codes (no scaling) -> Conv(3->16, 2x2) - ReLU - MaxPool(2x2) - Conv(16->32, 2x2) - ReLU -
Conv(32->64, 2x2) - ReLU -> E -> recurrent cell -> the actor and the critic, each
Linear(H, 64) - Tanh - Linear(64, A or 1). Every ``nn.Linear`` weight is drawn from N(0, 1) with
each row scaled to unit norm, every ``nn.Linear`` bias is zero (rl-starter-files' ``init_params``).
The authors' GateL0RD agent applies that init to its cell too, whose g, r, p and o are
``nn.Linear`` layers there, so GateL0RD's layers start the same way here; ``nn.LSTMCell`` and
``nn.GRUCell`` keep PyTorch's own initialisation, as in rl-starter-files. The heads read the
cell's output: h for the LSTM and the GRU, y_t for GateL0RD.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from world_models.cell import GateL0RDCell
from world_models.module import GateL0RD

CELLS = ("lstm", "gru", "gatelord")


def _unit_rows_(weight: Tensor, bias: Tensor | None) -> None:
    """N(0, 1) weights, each row (last dim: one unit's inputs) of unit norm; zero bias."""
    with torch.no_grad():
        weight.normal_(0.0, 1.0)
        weight /= weight.square().sum(-1, keepdim=True).sqrt()
        if bias is not None:
            bias.zero_()


def init_linear(module: nn.Module) -> None:
    """rl-starter-files' init of every linear layer: N(0, 1) rows of unit norm, zero bias.

    For an ``nn.Linear``, and for the layers of a :class:`GateL0RDCell` (its g/r and p/o
    weights, stacked in pairs: ``[2, out, in]``, each row of each layer normalised).
    """
    if isinstance(module, nn.Linear):
        _unit_rows_(module.weight, module.bias)
    elif isinstance(module, GateL0RDCell):
        for weight, bias in zip(module.gr_weights, module.gr_biases, strict=True):
            _unit_rows_(weight, bias)
        _unit_rows_(module.po_weight, module.po_bias)


class ACModel(nn.Module):
    """Convolutional embedding -> recurrent cell -> actor and critic.

    Args:
        n_actions: A.
        cell: "lstm" (``nn.LSTMCell``), "gru" (``nn.GRUCell``) or "gatelord"
            (:class:`world_models.GateL0RD`, one layer).
        hidden_size: H. Default: ``64``.
        view: the (height, width) of the view. Default: ``(7, 7)``.
        gate_noise_std: sigma of GateL0RD's gate noise (drawn in training mode). Default: ``0.1``.

    Attributes:
        memory_size: M, the width of the memory tensor the agent carries between steps.
        embedding_size: E.
    """

    def __init__(self, n_actions: int, cell: str = "lstm", hidden_size: int = 64,
                 view: tuple[int, int] = (7, 7), gate_noise_std: float = 0.1) -> None:
        super().__init__()
        if cell not in CELLS:
            raise ValueError(f"ACModel: cell must be one of {CELLS}, got {cell!r}")
        self.cell, self.hidden_size, self.n_actions = cell, hidden_size, n_actions
        self.image_conv = nn.Sequential(
            nn.Conv2d(3, 16, (2, 2)), nn.ReLU(), nn.MaxPool2d((2, 2)),
            nn.Conv2d(16, 32, (2, 2)), nn.ReLU(),
            nn.Conv2d(32, 64, (2, 2)), nn.ReLU(),
        )
        n, m = view
        self.embedding_size = ((n - 1) // 2 - 2) * ((m - 1) // 2 - 2) * 64
        if cell == "lstm":
            self.core = nn.LSTMCell(self.embedding_size, hidden_size)
        elif cell == "gru":
            self.core = nn.GRUCell(self.embedding_size, hidden_size)
        else:
            self.core = GateL0RD(self.embedding_size, hidden_size, gate_noise_std=gate_noise_std)
        self.memory_size = 2 * hidden_size if cell == "lstm" else hidden_size
        self.actor = nn.Sequential(nn.Linear(hidden_size, 64), nn.Tanh(), nn.Linear(64, n_actions))
        self.critic = nn.Sequential(nn.Linear(hidden_size, 64), nn.Tanh(), nn.Linear(64, 1))
        self.apply(init_linear)

    def embed(self, image: Tensor) -> Tensor:
        """``[B, 7, 7, 3]`` view (integer codes, any dtype) -> ``[B, E]``."""
        x = image.float().permute(0, 3, 1, 2)
        return self.image_conv(x).flatten(1)

    def step(self, emb: Tensor, memory: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """One cell step: ``[B, E]``, ``[B, M]`` -> y ``[B, H]``, new memory ``[B, M]``, gates.

        ``gates`` is Lambda_t ``[B, H]`` for GateL0RD and ``None`` for the other cells.
        """
        if self.cell == "lstm":
            h, c = self.core(emb, (memory[:, : self.hidden_size], memory[:, self.hidden_size :]))
            return h, torch.cat([h, c], dim=1), None
        if self.cell == "gru":
            h = self.core(emb, memory)
            return h, h, None
        y, h, gates = self.core(emb[None], memory[None], return_gates=True)
        return y[0], h[0], gates[0, 0]

    def unroll(self, emb: Tensor, memory: Tensor, mask: Tensor
               ) -> tuple[Tensor, Tensor, Tensor | None]:
        """The cell over T steps with episode starts: ``[T, B, E]``, ``[B, M]``, ``[T, B]``.

        The memory entering step t is multiplied by ``mask[t]`` (0 where an episode starts).
        GateL0RD runs as one call of :class:`world_models.GateL0RD` with ``mask``; the LSTM and
        the GRU step by step.

        Returns:
            y ``[T, B, H]``, the memory after each step ``[T, B, M]`` (unmasked), and the gates
            ``[T, B, H]`` (``None`` for the LSTM and the GRU).
        """
        if self.cell == "gatelord":
            y, _, gates, states = self.core(emb, memory[None], return_gates=True, mask=mask,
                                            return_states=True)
            return y, states[0], gates[0]
        ys, memories = [], []
        for t in range(emb.shape[0]):
            y, memory, _ = self.step(emb[t], memory * mask[t, :, None])
            ys.append(y)
            memories.append(memory)
        return torch.stack(ys), torch.stack(memories), None

    def heads(self, y: Tensor) -> tuple[Tensor, Tensor]:
        """Actor logits ``[B, A]`` (log-softmax) and critic values ``[B]``."""
        return torch.log_softmax(self.actor(y), dim=-1), self.critic(y).squeeze(-1)

    def forward(self, image: Tensor, memory: Tensor
                ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """One agent step: logits ``[B, A]``, values ``[B]``, new memory ``[B, M]``, gates."""
        y, memory, gates = self.step(self.embed(image), memory)
        logits, value = self.heads(y)
        return logits, value, memory, gates
