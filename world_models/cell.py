"""The GateL0RD cell (supplement A): a reference implementation, one line per equation.

Symbols used in this module: B = batch, I = input size (output of f_pre), H = latent size
(``hidden_size``), O = output size.

The fast path over whole sequences (:mod:`world_models.gatel0rd`) reads the same parameters and is
tested to be equivalent to looping :meth:`GateL0RDCell.forward` over time.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from world_models.config import GATE_PENALTIES, GATE_TYPES


class HeavisideST(torch.autograd.Function):
    """Heaviside step Theta(x) = [x > 0] with a straight-through gradient (identity backward)."""

    generate_vmap_rule = True  # elementwise: torch.func.vmap may batch it (ensembles)

    @staticmethod
    def forward(x: Tensor) -> Tensor:
        """Returns 1.0 where ``x > 0`` and 0.0 elsewhere, in the dtype of ``x``."""
        return (x > 0).to(x.dtype)

    @staticmethod
    def setup_context(ctx, inputs: tuple, output: Tensor) -> None:
        """Nothing to save: the backward is the identity."""

    @staticmethod
    def backward(ctx, grad_output: Tensor) -> Tensor:
        """Passes the gradient on unchanged (straight-through estimator)."""
        return grad_output


def heaviside_st(x: Tensor) -> Tensor:
    """Theta(x) with straight-through gradient; see :class:`HeavisideST`."""
    return HeavisideST.apply(x)


def retanh(s: Tensor) -> Tensor:
    """ReTanh(s) = max(0, tanh(s))."""
    return s.tanh().clamp(min=0)


GATE_FUNCTIONS = {"retanh": retanh, "sigmoid": torch.sigmoid, "heaviside": heaviside_st}


def gate_penalty(gate: Tensor, kind: str = "l0") -> Tensor:
    """Per-element gate regulariser: Theta(Lambda) ("l0", straight-through), |Lambda| or Lambda^2.

    With the straight-through Theta, the gradient of the "l0" term with respect to the gate
    pre-activation s is dLambda/ds (for ReTanh: 1 - tanh(s)^2 where s > 0, else 0).

    Args:
        gate: Lambda, any shape.
        kind: "l0", "l1" or "l2".

    Returns:
        A tensor of the shape of ``gate``; its mean is ``gate_reg``.
    """
    if kind == "l0":
        return heaviside_st(gate)
    if kind == "l1":
        return gate.abs()
    if kind == "l2":
        return gate.square()
    raise ValueError(f"gate_penalty: kind must be one of {GATE_PENALTIES}, got {kind!r}")


class _MeanHeavisideST(torch.autograd.Function):
    """mean(Theta(x)) with the straight-through gradient 1 / numel.

    One reduction forward; the gradient is an expanded scalar, so no x-sized temporaries.
    """

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        ctx.shape = x.shape
        return x.sign().clamp_(min=0).sum() / x.numel()  # Theta(x) = max(0, sign(x))

    @staticmethod
    def backward(ctx, grad_output: Tensor) -> Tensor:
        return (grad_output / math.prod(ctx.shape)).expand(ctx.shape)


def mean_gate_penalty(gate: Tensor, kind: str = "l0") -> Tensor:
    """``gate_penalty(gate, kind).mean()``: the gate_reg of the loss.

    The "l0" case is one reduction with a constant straight-through gradient (the same values
    and gradients as the element-wise form, without its temporaries).
    """
    if kind == "l0":
        return _MeanHeavisideST.apply(gate)
    return gate_penalty(gate, kind).mean()


def gr_widths(hidden_size: int, gate_layers: int) -> tuple[int, ...]:
    """Output widths of the ``gate_layers`` layers of g (and of r): 2^(L-1) H, ..., 2H, H.

    As in the authors' released cell (martius-lab/GateL0RD): L = 1: H; L = 2: 2H, H;
    L = 3: 4H, 2H, H. Layer l reads the previous layer's output (layer 0 reads [x, h]).

    Examples::

        >>> gr_widths(4, 1), gr_widths(4, 3)
        ((4,), (16, 8, 4))
    """
    return tuple(hidden_size << (gate_layers - 1 - layer) for layer in range(gate_layers))


class GateL0RDCell(nn.Module):
    r"""GateL0RD cell: a latent state that changes only where its gate opens.

    With :math:`u_t = [x_t, h_{t-1}]` and :math:`v_t = [x_t, h_t]`:

    .. math::
        s_t = g(u_t) + \epsilon_t, \quad \epsilon_t \sim \mathcal{N}(0, \sigma^2 I)
              \text{ (training mode only)} \\
        \Lambda_t = \max(0, \tanh(s_t)) \\
        \hat h_t = r(u_t) \\
        h_t = \Lambda_t \odot \hat h_t + (1 - \Lambda_t) \odot h_{t-1} \\
        y_t = p(v_t) \odot o(v_t)

    g is an MLP with tanh hidden layers and a linear output, r a tanh MLP, both with the layer
    widths of the authors' released code, (I+H) -> 2^(L-1) H -> ... -> 2H -> H for L layers
    (:func:`gr_widths`; L = 1: (I+H) -> H, L = 3: (I+H) -> 4H -> 2H -> H); p is a tanh layer and o
    a sigmoid layer (both (I+H) -> O). The sparsity loss is ``lambda * mean(Theta(Lambda))``
    (:func:`gate_penalty`).

    Args:
        input_size: I, size of x_t.
        hidden_size: H, size of the latent state h_t.
        output_size: O, size of y_t.
        gate_layers: number of layers of g and of r (1-3). Default: ``1``.
        gate_noise_std: sigma of the gate noise in training mode. Default: ``0.1``.
        gate: "retanh" (default), "sigmoid" (Lambda = sigmoid(s)) or "heaviside"
            (Lambda = Theta(s), straight-through gradient).
        output_gate: if ``False``, y_t = p(v_t). Default: ``True``.

    Inputs: x, h, generator=None, noise=None
        - **x** of shape ``[B, I]``: input.
        - **h** of shape ``[B, H]``: previous latent state h_{t-1}.
        - **generator**: ``torch.Generator`` for the gate noise (training mode only).
        - **noise** of shape ``[B, H]``: a pre-drawn epsilon_t (already scaled by sigma), added
          instead of drawing one; the caller decides the mode. Default: drawn in training mode.

    Outputs: y, h_new, gate
        - **y** of shape ``[B, O]``: cell output y_t.
        - **h_new** of shape ``[B, H]``: latent state h_t.
        - **gate** of shape ``[B, H]``: gate activation Lambda_t.

    Attributes:
        gr_weights: per layer l a ``[2, out_l, in_l]`` tensor with out_l = 2^(L-1-l) H
            (:func:`gr_widths`), in_0 = I + H and in_l = out_{l-1}; ``[0]`` belongs to g, ``[1]``
            to r. Viewed as ``[2 out_0, in_0]``, layer 0 is the fused g/r projection of the fast
            path. The last layer has out = H.
        gr_biases: per layer l a ``[2, out_l]`` tensor.
        gr_widths: the out_l, ``(out_0, ..., H)``.
        po_weight: ``[2, O, I + H]`` (``[1, O, I + H]`` without output gate); ``[0]`` is p,
            ``[1]`` is o.
        po_bias: ``[2, O]`` (``[1, O]``).

    Initialisation: every weight and bias of a layer with fan-in n is drawn from
    U(-1/sqrt(n), 1/sqrt(n)), as for ``nn.Linear``.

    Examples::

        >>> cell = GateL0RDCell(input_size=3, hidden_size=4, output_size=2).eval()
        >>> x, h = torch.randn(5, 3), torch.zeros(5, 4)
        >>> y, h_new, gate = cell(x, h)
        >>> y.shape, h_new.shape, gate.shape
        (torch.Size([5, 2]), torch.Size([5, 4]), torch.Size([5, 4]))
        >>> bool((gate >= 0).all() and (gate <= 1).all())
        True
    """

    def __init__(
        self,
        input_size: int,
        hidden_size: int,
        output_size: int,
        gate_layers: int = 1,
        gate_noise_std: float = 0.1,
        gate: str = "retanh",
        output_gate: bool = True,
    ) -> None:
        super().__init__()
        for name, value in (("input_size", input_size), ("hidden_size", hidden_size),
                            ("output_size", output_size)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"GateL0RDCell: {name} must be a positive int, got {value!r}")
        if gate not in GATE_TYPES:
            raise ValueError(f"GateL0RDCell: gate must be one of {GATE_TYPES}, got {gate!r}")
        if gate_layers not in (1, 2, 3):
            raise ValueError(f"GateL0RDCell: gate_layers must be 1, 2 or 3, got {gate_layers!r}")
        if gate_noise_std < 0:
            raise ValueError(f"GateL0RDCell: gate_noise_std must be >= 0, got {gate_noise_std}")
        self.input_size, self.hidden_size, self.output_size = input_size, hidden_size, output_size
        self.gate_layers, self.gate_noise_std = gate_layers, float(gate_noise_std)
        self.gate, self.output_gate = gate, output_gate
        self.gate_fn = GATE_FUNCTIONS[gate]
        self.gr_widths = gr_widths(hidden_size, gate_layers)  # out_l
        ins = (input_size + hidden_size, *self.gr_widths[:-1])  # in_l
        self.gr_weights = nn.ParameterList(
            [nn.Parameter(torch.empty(2, n_out, n_in))
             for n_out, n_in in zip(self.gr_widths, ins, strict=True)]
        )
        self.gr_biases = nn.ParameterList(
            [nn.Parameter(torch.empty(2, n_out)) for n_out in self.gr_widths]
        )
        heads = 2 if output_gate else 1
        self.po_weight = nn.Parameter(torch.empty(heads, output_size, input_size + hidden_size))
        self.po_bias = nn.Parameter(torch.empty(heads, output_size))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Draws every parameter from U(-1/sqrt(fan_in), 1/sqrt(fan_in)) (as ``nn.Linear``)."""
        pairs = [*zip(self.gr_weights, self.gr_biases, strict=True),
                 (self.po_weight, self.po_bias)]
        for weight, bias in pairs:
            bound = 1.0 / math.sqrt(weight.shape[-1])
            nn.init.uniform_(weight, -bound, bound)
            nn.init.uniform_(bias, -bound, bound)

    def extra_repr(self) -> str:
        """Sizes and the non-default options."""
        out = f"{self.input_size}, {self.hidden_size}, {self.output_size}"
        if self.gate_layers != 1:
            out += f", gate_layers={self.gate_layers}"
        if self.gate != "retanh":
            out += f", gate={self.gate!r}"
        if self.gate_noise_std != 0.1:
            out += f", gate_noise_std={self.gate_noise_std}"
        if not self.output_gate:
            out += ", output_gate=False"
        return out

    def _mlp(self, u: Tensor, which: int) -> Tensor:
        """Half ``which`` (0: g, 1: r) of the g/r MLP, without the output activation."""
        a = u
        for layer, (weight, bias) in enumerate(zip(self.gr_weights, self.gr_biases, strict=True)):
            if layer > 0:
                a = a.tanh()
            a = F.linear(a, weight[which], bias[which])
        return a

    def g(self, u: Tensor) -> Tensor:
        """The g-network: gate pre-activation ``[B, I + H] -> [B, H]`` (tanh hidden, linear out)."""
        return self._mlp(u, 0)

    def r(self, u: Tensor) -> Tensor:
        """The r-network: proposed latent state ``[B, I + H] -> [B, H]`` (tanh MLP)."""
        return self._mlp(u, 1).tanh()

    def p(self, v: Tensor) -> Tensor:
        """The p-layer: output proposal ``[B, I + H] -> [B, O]`` (tanh)."""
        return F.linear(v, self.po_weight[0], self.po_bias[0]).tanh()

    def o(self, v: Tensor) -> Tensor:
        """The o-layer: output gate ``[B, I + H] -> [B, O]`` (sigmoid)."""
        return torch.sigmoid(F.linear(v, self.po_weight[1], self.po_bias[1]))

    def draw_noise(self, like: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Draws epsilon ~ N(0, sigma^2) of the shape of ``like`` from ``generator``."""
        eps = torch.randn(like.shape, generator=generator, dtype=like.dtype, device=like.device)
        return eps * self.gate_noise_std

    def forward(
        self,
        x: Tensor,
        h: Tensor,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """One step of the equations in the class docstring; see there for shapes."""
        u = torch.cat([x, h], dim=-1)  # [B, I + H]
        s = self.g(u)
        if noise is None and self.training and self.gate_noise_std > 0:
            noise = self.draw_noise(s, generator)
        if noise is not None:
            s = s + noise
        gate = self.gate_fn(s)  # Lambda
        h_new = gate * self.r(u) + (1 - gate) * h
        v = torch.cat([x, h_new], dim=-1)  # [B, I + H]
        y = self.p(v) * self.o(v) if self.output_gate else self.p(v)
        return y, h_new, gate
