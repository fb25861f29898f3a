"""``GateL0RD``: stacked GateL0RD cells with the calling convention of ``torch.nn.GRU``.

Symbols: T = time steps, B = batch, I = ``input_size``, H = ``hidden_size``, L = ``num_layers``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from world_models.cell import GateL0RDCell

IMPLS = ("fast", "reference")


class GateL0RD(nn.Module):
    r"""A multi-layer GateL0RD network over a sequence, shaped like :class:`torch.nn.GRU`.

    Each layer is a :class:`~world_models.cell.GateL0RDCell` with output size H; for each
    element of the input sequence each layer computes

    .. math::
        \Lambda_t = \max(0, \tanh(g([x_t, h_{t-1}]) + \epsilon_t)) \\
        h_t = \Lambda_t \odot r([x_t, h_{t-1}]) + (1 - \Lambda_t) \odot h_{t-1} \\
        y_t = p([x_t, h_t]) \odot o([x_t, h_t])

    where :math:`\epsilon_t \sim \mathcal{N}(0, \sigma^2)` is drawn in training mode only. The
    input of layer l > 0 is the output y_t of layer l - 1. Unlike the GRU, the output y_t is not
    the hidden state h_t. The sparsity penalty of the paper is ``lambda * mean(Theta(gates))``
    (:func:`~world_models.cell.mean_gate_penalty` on the gates returned with
    ``return_gates=True``).

    Args:
        input_size: the number of expected features in the input x.
        hidden_size: the number of features in the hidden state h (and in the output y).
        num_layers: number of stacked GateL0RD layers. Default: ``1``.
        batch_first: if ``True``, input and output (and gates) are ``(batch, seq, feature)``
            instead of ``(seq, batch, feature)``; h_0 and h_n are never batch first, as for
            ``nn.GRU``. Default: ``False``.
        gate_layers: layers of the g- and r-networks of each cell (1-3). Default: ``1``.
        gate_noise_std: sigma of the gate noise in training mode. Default: ``0.1``.
        gate: "retanh" (default), "sigmoid" or "heaviside" (see ``GateL0RDCell``).
        output_gate: if ``False``, y_t = p([x_t, h_t]). Default: ``True``.
        impl: "fast" (default): the input products of every step run as one product before the
            time loop and the outputs after it, only the products with h_{t-1} are in the loop;
            "reference": :meth:`GateL0RDCell.forward` step by step. Both give the same values
            and gradients up to floating-point rounding, and use the same gate noise.

    Inputs: input, h_0, return_gates=False, generator=None, *, mask=None, return_states=False
        - **input**: tensor of shape ``(T, I)`` (unbatched), ``(T, B, I)`` or, with
          ``batch_first=True``, ``(B, T, I)``.
        - **h_0**: tensor of shape ``(L, H)`` (unbatched) or ``(L, B, H)``, the initial hidden
          state of each layer. Default: zeros.
        - **return_gates**: if ``True``, also return the gate activations.
        - **generator**: ``torch.Generator`` the gate noise is drawn from (training mode).
        - **mask** (keyword, not in ``nn.GRU``): tensor of shape ``(T,)``, ``(T, B)`` or, batch
          first, ``(B, T)``; every layer's h_{t-1} is multiplied by ``mask[t]`` before step t
          (0 starts a new episode there: the state restarts from zeros). Default: no mask.
        - **return_states** (keyword): if ``True``, also return every layer's h_t for every t.

    Outputs: output, h_n (then gates with ``return_gates=True``, then states with
    ``return_states=True``)
        - **output**: tensor of shape ``(T, H)``, ``(T, B, H)`` or ``(B, T, H)``: y_t of the
          last layer for every t.
        - **h_n**: tensor of shape ``(L, H)`` or ``(L, B, H)``: h_T of each layer.
        - **gates**: tensor of shape ``(L, T, H)``, ``(L, T, B, H)`` or, batch first,
          ``(L, B, T, H)``: Lambda_t of each layer (differentiable).
        - **states**: the shape of gates: h_t of each layer (h_n is ``states[:, -1]`` unless
          batch first, then ``states[:, :, -1]``).

    Attributes:
        cells: the ``nn.ModuleList`` of the L ``GateL0RDCell`` (parameters, state_dict keys
            ``cells.{l}.*``).

    Examples::

        >>> rnn = GateL0RD(10, 20, num_layers=2).eval()
        >>> x, h0 = torch.randn(5, 3, 10), torch.zeros(2, 3, 20)
        >>> output, hn = rnn(x, h0)
        >>> output.shape, hn.shape
        (torch.Size([5, 3, 20]), torch.Size([2, 3, 20]))
        >>> output, hn, gates = rnn(x, return_gates=True)
        >>> gates.shape
        torch.Size([2, 5, 3, 20])
    """

    def __init__(self, input_size: int, hidden_size: int, num_layers: int = 1,
                 batch_first: bool = False, gate_layers: int = 1, gate_noise_std: float = 0.1,
                 gate: str = "retanh", output_gate: bool = True, impl: str = "fast") -> None:
        super().__init__()
        if not isinstance(num_layers, int) or num_layers < 1:
            raise ValueError(f"GateL0RD: num_layers must be a positive int, got {num_layers!r}")
        if impl not in IMPLS:
            raise ValueError(f"GateL0RD: impl must be one of {IMPLS}, got {impl!r}")
        self.input_size, self.hidden_size, self.num_layers = input_size, hidden_size, num_layers
        self.batch_first, self.impl = batch_first, impl
        self.cells = nn.ModuleList(
            GateL0RDCell(input_size if layer == 0 else hidden_size, hidden_size, hidden_size,
                         gate_layers=gate_layers, gate_noise_std=gate_noise_std, gate=gate,
                         output_gate=output_gate)
            for layer in range(num_layers)
        )

    def extra_repr(self) -> str:
        """Sizes and the non-default options."""
        out = f"{self.input_size}, {self.hidden_size}"
        if self.num_layers != 1:
            out += f", num_layers={self.num_layers}"
        if self.batch_first:
            out += ", batch_first=True"
        if self.impl != "fast":
            out += f", impl={self.impl!r}"
        return out

    def forward(self, input: Tensor, h0: Tensor | None = None, return_gates: bool = False,
                generator: torch.Generator | None = None, *, mask: Tensor | None = None,
                return_states: bool = False):
        """Runs the layers over the sequence; see the class docstring for shapes."""
        unbatched = input.dim() == 2
        if input.dim() not in (2, 3) or input.shape[-1] != self.input_size:
            raise ValueError(f"GateL0RD: expected input (T, [B,] {self.input_size}), "
                             f"got {tuple(input.shape)}")
        x = input.unsqueeze(1) if unbatched else (input.transpose(0, 1) if self.batch_first
                                                  else input)  # [T, B, I]
        batch = x.shape[1]
        if h0 is None:
            h0 = x.new_zeros(self.num_layers, batch, self.hidden_size)
        elif unbatched:
            h0 = h0.unsqueeze(1)
        if h0.shape != (self.num_layers, batch, self.hidden_size):
            raise ValueError(f"GateL0RD: expected h0 {(self.num_layers, batch, self.hidden_size)}"
                             f", got {tuple(h0.shape)}")
        if mask is not None:
            mask = mask.unsqueeze(1) if unbatched else (mask.t() if self.batch_first else mask)
            if mask.shape != x.shape[:2]:
                raise ValueError(f"GateL0RD: expected mask {tuple(x.shape[:2])} (time-major), "
                                 f"got {tuple(mask.shape)}")
            mask = mask.to(x.dtype)[..., None]  # [T, B, 1]
        run = self._layer_fast if self.impl == "fast" else self._layer_reference
        h_n, gates, states = [], [], []
        for layer, cell in enumerate(self.cells):
            noise = None
            if self.training and cell.gate_noise_std > 0:
                noise = cell.draw_noise(x.new_empty(x.shape[0], batch, self.hidden_size),
                                        generator)
            x, h_all, gate = run(cell, x, h0[layer], noise, mask)
            h_n.append(h_all[-1])
            gates.append(gate)
            states.append(h_all)
        # [L, B, H]; [L, T, B, H] each
        h_n, gates, states = torch.stack(h_n), torch.stack(gates), torch.stack(states)
        if unbatched:
            x, h_n = x.squeeze(1), h_n.squeeze(1)
            gates, states = gates.squeeze(2), states.squeeze(2)
        elif self.batch_first:
            x, gates, states = x.transpose(0, 1), gates.transpose(1, 2), states.transpose(1, 2)
        return (x, h_n) + ((gates,) if return_gates else ()) + ((states,) if return_states else ())

    @staticmethod
    def _layer_reference(cell: GateL0RDCell, x: Tensor, h: Tensor, noise: Tensor | None,
                         mask: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """One layer as a loop of cell steps: y, h_1 .. h_T and gates, ``[T, B, H]`` each."""
        ys, hs, gates = [], [], []
        for t in range(x.shape[0]):
            if mask is not None:
                h = h * mask[t]
            y, h, gate = cell(x[t], h, noise=None if noise is None else noise[t])
            ys.append(y)
            hs.append(h)
            gates.append(gate)
        return torch.stack(ys), torch.stack(hs), torch.stack(gates)

    @staticmethod
    def _layer_fast(cell: GateL0RDCell, x: Tensor, h: Tensor, noise: Tensor | None,
                    mask: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """One layer with the input products and the outputs outside the time loop."""
        inp, hid = x.shape[-1], cell.hidden_size
        w0, b0 = cell.gr_weights[0], cell.gr_biases[0]  # [2, out_0, I + H], [2, out_0]
        out0 = w0.shape[1]
        # g/r layer 0: x part and biases for all steps at once; rows [g; r]
        a_x = F.linear(x, w0[..., :inp].flatten(0, 1), b0.flatten())  # [T, B, 2 out_0]
        w0h = w0[..., inp:].flatten(0, 1)  # [2 out_0, H]
        deeper = list(zip(cell.gr_weights[1:], cell.gr_biases[1:], strict=True))
        hs, gates = [], []
        for t in range(x.shape[0]):
            if mask is not None:
                h = h * mask[t]
            a = torch.addmm(a_x[t], h, w0h.t())
            s, r = a[:, :out0], a[:, out0:]
            for weight, bias in deeper:
                s = F.linear(s.tanh(), weight[0], bias[0])
                r = F.linear(r.tanh(), weight[1], bias[1])
            if noise is not None:
                s = s + noise[t]
            gate = cell.gate_fn(s)
            h = gate * r.tanh() + (1 - gate) * h
            hs.append(h)
            gates.append(gate)
        h_all = torch.stack(hs)  # [T, B, H]
        po = F.linear(torch.cat([x, h_all], dim=-1), cell.po_weight.flatten(0, 1),
                      cell.po_bias.flatten())  # [T, B, heads H]: [p; o] pre-activations
        y = po[..., :hid].tanh()
        if cell.output_gate:
            y = y * torch.sigmoid(po[..., hid:])
        return y, h_all, torch.stack(gates)
