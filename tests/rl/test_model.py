"""rl.model.ACModel: rl-starter-files' architecture, initialisation and memory layout."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from rl.model import ACModel
from world_models import GateL0RD


def _count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def test_the_lstm_agent_has_rl_starter_files_parameter_count():
    # conv 208 + 2080 + 8256, LSTMCell(64, 64) 33280, actor 4160 + 455, critic 4160 + 65
    assert _count(ACModel(7, "lstm")) == 52_664


def test_the_other_cells_replace_only_the_lstm():
    lstm, gru, gl = ACModel(7, "lstm"), ACModel(7, "gru"), ACModel(7, "gatelord")
    rest = _count(lstm) - _count(lstm.core)
    assert _count(gru) - _count(gru.core) == rest == _count(gl) - _count(gl.core)
    assert isinstance(gl.core, GateL0RD)
    assert (lstm.memory_size, gru.memory_size, gl.memory_size) == (128, 64, 64)


def test_linear_layers_have_unit_norm_rows_and_zero_bias():
    torch.manual_seed(0)
    model = ACModel(7, "gatelord")
    linears = [m for m in model.modules() if isinstance(m, nn.Linear)]
    assert len(linears) == 4
    for lin in linears:
        torch.testing.assert_close(lin.weight.norm(dim=1), torch.ones(lin.out_features))
        assert torch.all(lin.bias == 0)


def test_gatelord_layers_start_as_the_authors_linear_layers():
    # their cell's g, r, p, o are nn.Linear, which the agent's init_params reaches: N(0, 1) rows
    # of unit norm, zero bias; here they are stacked in pairs [2, out, in]
    torch.manual_seed(0)
    cell = ACModel(7, "gatelord").core.cells[0]
    weights = [*cell.gr_weights, cell.po_weight]
    biases = [*cell.gr_biases, cell.po_bias]
    assert [tuple(w.shape) for w in weights] == [(2, 64, 128), (2, 64, 128)]
    for weight, bias in zip(weights, biases, strict=True):
        torch.testing.assert_close(weight.norm(dim=-1), torch.ones(weight.shape[:-1]))
        assert torch.all(bias == 0)
        assert weight.std().item() == pytest.approx(128 ** -0.5, rel=0.05)  # not U(+-1/sqrt(128))
        assert not torch.equal(weight[0], weight[1])  # g and r (p and o) drawn apart
    # the LSTM and the GRU keep PyTorch's init (rl-starter-files: LSTMCell is no "Linear")
    for kind in ("lstm", "gru"):
        core = ACModel(7, kind).core
        assert core.bias_ih.abs().max() > 0
        assert core.weight_hh.abs().max() <= 64 ** -0.5


@pytest.mark.parametrize("cell", ["lstm", "gru", "gatelord"])
def test_unroll_equals_stepping_with_the_mask(cell):
    torch.manual_seed(1)
    model = ACModel(7, cell).eval()
    emb = torch.randn(6, 3, 64)
    memory = torch.randn(3, model.memory_size)
    mask = torch.ones(6, 3)
    mask[2, 1] = mask[4, 0] = 0.0
    ys, memories, gates = model.unroll(emb, memory, mask)
    mem = memory
    for t in range(6):
        y, mem, gate = model.step(emb[t], mem * mask[t, :, None])
        torch.testing.assert_close(ys[t], y)
        torch.testing.assert_close(memories[t], mem)
        if cell == "gatelord":
            torch.testing.assert_close(gates[t], gate)
    assert (gates is None) == (cell != "gatelord")
    # a zero mask is a fresh start: the same as running from zero memory
    fresh, _, _ = model.unroll(emb[4:, :1], torch.zeros(1, model.memory_size), mask[4:, :1])
    torch.testing.assert_close(ys[4:, :1], fresh)


def test_the_heads_read_the_cell_output_and_the_lstm_memory_is_h_and_c():
    torch.manual_seed(2)
    model = ACModel(7, "lstm").eval()
    image = torch.randint(0, 11, (4, 7, 7, 3), dtype=torch.uint8)
    logits, value, memory, gates = model(image, torch.zeros(4, 128))
    h, c = model.core(model.embed(image))
    torch.testing.assert_close(memory, torch.cat([h, c], 1))
    torch.testing.assert_close(value, model.critic(h)[:, 0])
    torch.testing.assert_close(logits.exp().sum(1), torch.ones(4))
    assert gates is None
    gl = ACModel(7, "gatelord").eval()
    logits, value, memory, gates = gl(image, torch.zeros(4, 64))
    y, h, lam = gl.core.cells[0](gl.embed(image), torch.zeros(4, 64))
    torch.testing.assert_close(memory, h)
    torch.testing.assert_close(value, gl.critic(y)[:, 0])
    torch.testing.assert_close(gates, lam)


def test_the_view_is_read_as_raw_integer_codes():
    model = ACModel(7, "gru")
    image = torch.randint(0, 11, (2, 7, 7, 3))
    torch.testing.assert_close(model.embed(image.to(torch.uint8)),
                               model.image_conv(image.float().permute(0, 3, 1, 2)).flatten(1))
