"""world_models.GateL0RD: the nn.GRU-shaped module against hand-stepped GateL0RDCells."""

from __future__ import annotations

import doctest

import pytest
import torch
from torch import nn

import world_models.module
from world_models import GateL0RD, GateL0RDCell
from world_models.cell import mean_gate_penalty


def _hand_loop(cells, x, h0, noises=None):
    """Steps each GateL0RDCell by hand, time-major: outputs, h_n, gates [L, T, B, H]."""
    inp, hs, all_gates = x, [], []
    for layer, cell in enumerate(cells):
        h, ys, gates = h0[layer], [], []
        for t in range(inp.shape[0]):
            noise = None if noises is None else noises[layer][t]
            y, h, gate = cell(inp[t], h, noise=noise)
            ys.append(y)
            gates.append(gate)
        inp = torch.stack(ys)
        hs.append(h)
        all_gates.append(torch.stack(gates))
    return inp, torch.stack(hs), torch.stack(all_gates)


@pytest.mark.parametrize("impl", ["fast", "reference"])
@pytest.mark.parametrize(("layers", "gate_layers", "gate", "output_gate"),
                         [(1, 1, "retanh", True), (3, 2, "retanh", True),
                          (2, 3, "sigmoid", False), (2, 1, "heaviside", True)])
def test_equals_stepping_the_cells_by_hand(impl, layers, gate_layers, gate, output_gate):
    torch.manual_seed(0)
    rnn = GateL0RD(3, 5, num_layers=layers, gate_layers=gate_layers, gate=gate,
                   output_gate=output_gate, impl=impl).double().eval()
    x = torch.randn(7, 4, 3, dtype=torch.float64)
    h0 = torch.randn(layers, 4, 5, dtype=torch.float64)
    out, hn, gates = rnn(x, h0, return_gates=True)
    ref_out, ref_hn, ref_gates = _hand_loop(rnn.cells, x, h0)
    torch.testing.assert_close(out, ref_out, rtol=0, atol=1e-12)
    torch.testing.assert_close(hn, ref_hn, rtol=0, atol=1e-12)
    torch.testing.assert_close(gates, ref_gates, rtol=0, atol=1e-12)
    assert out.shape == (7, 4, 5) and hn.shape == (layers, 4, 5)
    assert gates.shape == (layers, 7, 4, 5)


def test_a_layer_feeds_its_output_not_its_hidden_state_to_the_next():
    torch.manual_seed(1)
    rnn = GateL0RD(3, 4, num_layers=2).eval()
    x = torch.randn(5, 2, 3)
    out, hn = rnn(x)
    y1, h1 = GateL0RD(3, 4).eval(), None
    y1.cells[0].load_state_dict(rnn.cells[0].state_dict())
    first, h1 = y1(x)
    second = GateL0RD(4, 4).eval()
    second.cells[0].load_state_dict(rnn.cells[1].state_dict())
    out2, h2 = second(first)
    torch.testing.assert_close(out, out2)
    torch.testing.assert_close(hn, torch.cat([h1, h2]))


def test_fast_and_reference_agree_in_values_and_gradients_with_noise():
    torch.manual_seed(2)
    fast = GateL0RD(3, 6, num_layers=2, gate_layers=2).double().train()
    ref = GateL0RD(3, 6, num_layers=2, gate_layers=2, impl="reference").double().train()
    ref.load_state_dict(fast.state_dict())
    x = torch.randn(9, 4, 3, dtype=torch.float64, requires_grad=True)
    h0 = torch.randn(2, 4, 6, dtype=torch.float64, requires_grad=True)
    results = []
    for rnn in (fast, ref):
        gen = torch.Generator().manual_seed(7)
        out, hn, gates = rnn(x, h0, return_gates=True, generator=gen)
        loss = out.square().sum() + hn.sin().sum() + mean_gate_penalty(gates)
        grads = torch.autograd.grad(loss, [x, h0, *rnn.parameters()])
        results.append((out, hn, gates, grads))
    for a, b in zip(results[0][:3], results[1][:3], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    for a, b in zip(results[0][3], results[1][3], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-11)


def test_the_noise_is_the_cells_noise_drawn_per_layer_over_time():
    torch.manual_seed(3)
    rnn = GateL0RD(2, 3, num_layers=2).double().train()
    x = torch.randn(4, 5, 2, dtype=torch.float64)
    out, hn, gates = rnn(x, return_gates=True, generator=torch.Generator().manual_seed(11))
    gen = torch.Generator().manual_seed(11)
    noises = [torch.randn(4, 5, 3, generator=gen, dtype=torch.float64) * 0.1 for _ in range(2)]
    ref = _hand_loop(rnn.cells, x, torch.zeros(2, 5, 3, dtype=torch.float64), noises)
    torch.testing.assert_close(out, ref[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(gates, ref[2], rtol=0, atol=1e-12)


def test_gate_noise_only_in_training_mode():
    torch.manual_seed(4)
    rnn = GateL0RD(3, 4)
    x = torch.randn(6, 2, 3)
    rnn.train()
    a, _ = rnn(x)
    b, _ = rnn(x)
    assert not torch.equal(a, b)
    rnn.eval()
    c, _ = rnn(x)
    d, _ = rnn(x)
    assert torch.equal(c, d)
    torch.testing.assert_close(c, _hand_loop(rnn.cells, x, torch.zeros(1, 2, 4))[0])


@pytest.mark.parametrize("impl", ["fast", "reference"])
def test_batch_first_is_the_transpose(impl):
    torch.manual_seed(5)
    tm = GateL0RD(3, 4, num_layers=2, impl=impl).eval()
    bf = GateL0RD(3, 4, num_layers=2, batch_first=True, impl=impl).eval()
    bf.load_state_dict(tm.state_dict())
    x = torch.randn(6, 2, 3)
    out, hn, gates = tm(x, return_gates=True)
    out_bf, hn_bf, gates_bf = bf(x.transpose(0, 1), return_gates=True)
    assert out_bf.shape == (2, 6, 4) and gates_bf.shape == (2, 2, 6, 4)
    torch.testing.assert_close(out_bf, out.transpose(0, 1))
    torch.testing.assert_close(hn_bf, hn)  # h_n is never batch first, as for nn.GRU
    torch.testing.assert_close(gates_bf, gates.transpose(1, 2))


def test_unbatched_input():
    torch.manual_seed(6)
    rnn = GateL0RD(3, 4, num_layers=2).eval()
    x = torch.randn(5, 3)
    out, hn, gates = rnn(x, return_gates=True)
    assert out.shape == (5, 4) and hn.shape == (2, 4) and gates.shape == (2, 5, 4)
    full, full_hn = rnn(x[:, None])
    torch.testing.assert_close(out, full[:, 0])
    torch.testing.assert_close(hn, full_hn[:, 0])


def test_h0_none_is_zeros_and_wrong_shapes_raise():
    torch.manual_seed(7)
    rnn = GateL0RD(3, 4, num_layers=2).eval()
    x = torch.randn(5, 2, 3)
    a = rnn(x)
    b = rnn(x, torch.zeros(2, 2, 4))
    torch.testing.assert_close(a[0], b[0], rtol=0, atol=0)
    torch.testing.assert_close(a[1], b[1], rtol=0, atol=0)
    c, _ = rnn(x, torch.ones(2, 2, 4))
    assert not torch.allclose(a[0], c)
    with pytest.raises(ValueError, match="h0"):
        rnn(x, torch.zeros(1, 2, 4))
    with pytest.raises(ValueError, match="input"):
        rnn(torch.randn(5, 2, 4))
    with pytest.raises(ValueError, match="impl"):
        GateL0RD(3, 4, impl="fused")


@pytest.mark.parametrize("impl", ["fast", "reference"])
def test_gradients_reach_every_parameter_the_input_and_h0(impl):
    torch.manual_seed(8)
    rnn = GateL0RD(3, 4, num_layers=2, gate_layers=2, impl=impl).train()
    x = torch.randn(6, 2, 3, requires_grad=True)
    h0 = torch.randn(2, 2, 4, requires_grad=True)
    out, hn, gates = rnn(x, h0, return_gates=True)
    (out.sum() + hn.sum() + mean_gate_penalty(gates)).backward()
    for name, param in [("x", x), ("h0", h0), *rnn.named_parameters()]:
        assert param.grad is not None and param.grad.abs().sum() > 0, name
        assert torch.isfinite(param.grad).all(), name


class _Tagger(nn.Module):
    """A small sequence model written for nn.GRU: embedding -> rnn -> linear read-out."""

    def __init__(self, rnn: nn.Module) -> None:
        super().__init__()
        self.embed, self.rnn, self.head = nn.Linear(2, 8), rnn, nn.Linear(8, 1)

    def forward(self, x, h0=None):
        out, hn = self.rnn(self.embed(x), h0)
        return self.head(out), hn


@pytest.mark.parametrize("kind", ["gru", "gatelord"])
def test_drop_in_for_nn_gru(kind):
    torch.manual_seed(9)
    make = {"gru": nn.GRU, "gatelord": GateL0RD}[kind]
    model = _Tagger(make(8, 8, num_layers=2, batch_first=True))
    # the task: y_t = running sum of x[:, :t + 1, 0], which needs memory
    x = torch.randn(16, 10, 2)
    target = x[..., :1].cumsum(1)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(30):
        pred, hn = model(x)
        loss = (pred - target).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert hn.shape == (2, 16, 8) and pred.shape == (16, 10, 1)
    assert losses[-1] < 0.5 * losses[0]
    # continuing a sequence from h_n equals running it whole (eval mode: no noise)
    model.eval()
    whole, _ = model(x)
    first, h = model(x[:, :4])
    rest, _ = model(x[:, 4:], h)
    torch.testing.assert_close(torch.cat([first, rest], 1), whole, rtol=1e-5, atol=1e-6)


def test_state_dict_is_the_cells():
    rnn = GateL0RD(3, 4, num_layers=2)
    assert isinstance(rnn.cells[1], GateL0RDCell)
    assert {k.split(".")[0] for k in rnn.state_dict()} == {"cells"}
    assert "num_layers=2" in repr(rnn)


@pytest.mark.parametrize("impl", ["fast", "reference"])
def test_mask_restarts_the_state_and_states_are_every_h(impl):
    torch.manual_seed(10)
    rnn = GateL0RD(3, 4, num_layers=2, impl=impl).double().eval()
    x = torch.randn(8, 2, 3, dtype=torch.float64)
    h0 = torch.randn(2, 2, 4, dtype=torch.float64)
    mask = torch.ones(8, 2, dtype=torch.float64)
    mask[3, 0] = 0.0  # sequence 0 starts over at t = 3; sequence 1 never does
    out, hn, gates, states = rnn(x, h0, return_gates=True, mask=mask, return_states=True)
    assert states.shape == (2, 8, 2, 4)
    torch.testing.assert_close(states[:, -1], hn)
    # sequence 0: steps 0..2 from h0, then steps 3.. from zeros; sequence 1: whole from h0
    a, ha = rnn(x[:3, :1], h0[:, :1])
    b, hb = rnn(x[3:, :1])
    c, hc = rnn(x[:, 1:], h0[:, 1:])
    torch.testing.assert_close(out[:, :1], torch.cat([a, b]), rtol=0, atol=1e-12)
    torch.testing.assert_close(out[:, 1:], c, rtol=0, atol=1e-12)
    torch.testing.assert_close(hn, torch.cat([hb, hc], 1), rtol=0, atol=1e-12)
    # the layer-0 states are the hand-stepped h
    _, _, _, unmasked = rnn(x, h0, return_gates=True, return_states=True)
    torch.testing.assert_close(states[:, :, 1], unmasked[:, :, 1], rtol=0, atol=1e-12)
    assert not torch.allclose(states[:, 3:, 0], unmasked[:, 3:, 0])
    bf = GateL0RD(3, 4, num_layers=2, batch_first=True, impl=impl).double().eval()
    bf.load_state_dict(rnn.state_dict())
    out_bf, _ = bf(x.transpose(0, 1), h0, mask=mask.t())
    torch.testing.assert_close(out_bf, out.transpose(0, 1), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="mask"):
        rnn(x, mask=mask.t())


def test_docstring_examples():
    result = doctest.testmod(world_models.module, extraglobs={"torch": torch})
    assert result.attempted > 0 and result.failed == 0
