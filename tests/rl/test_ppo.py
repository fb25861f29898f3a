"""rl.ppo: GAE, the clipped losses, BPTT chunks, memory masking, the L0 term, truncation, seeds."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from rl.ppo import PPO, PPOConfig, chunk_starts, gae, policy_loss, value_loss

SMALL = PPOConfig(env_id="MiniGrid-DoorKey-5x5-v0", num_envs=4, steps_per_env=16, epochs=2,
                  batch_size=16, recurrence=8, frames=64)


def test_gae_hand_computed():
    values = torch.tensor([[0.5], [0.6], [0.7]])
    # the episode ends with the last step: its V(s_T) is ignored
    adv = gae(torch.tensor([[0.0], [0.0], [1.0]]), values, torch.tensor([[0.0], [0.0], [1.0]]),
              torch.tensor([0.9]), gamma=0.9, lam=0.8)
    # A2 = 1 - 0.7; A1 = 0.9 * 0.7 - 0.6 + 0.72 A2; A0 = 0.9 * 0.6 - 0.5 + 0.72 A1
    torch.testing.assert_close(adv[:, 0], torch.tensor([0.21712, 0.246, 0.3]))
    # the episode ends with the first step: nothing after it flows back into A0
    adv = gae(torch.tensor([[1.0], [0.0], [0.0]]), values, torch.tensor([[1.0], [0.0], [0.0]]),
              torch.tensor([0.9]), gamma=0.9, lam=0.8)
    torch.testing.assert_close(adv[:, 0], torch.tensor([0.5, 0.1092, 0.11]))


def test_policy_loss_hand_computed():
    old = torch.zeros(4)
    new = torch.log(torch.tensor([1.5, 0.5, 0.5, 1.5]))
    adv = torch.tensor([1.0, 1.0, -1.0, -1.0])
    # per sample -min(rho A, clip(rho) A): -1.2 (clipped), -0.5, 0.8 (clipped), 1.5
    assert policy_loss(new, old, adv, 0.2).item() == pytest.approx((-1.2 - 0.5 + 0.8 + 1.5) / 4)
    assert policy_loss(old, old, adv, 0.2).item() == pytest.approx(0.0)


def test_value_loss_hand_computed():
    old, returns = torch.zeros(3), torch.ones(3)
    value = torch.tensor([0.5, -0.5, 0.1])
    # max((V - G)^2, (clip(V) - G)^2): max(0.25, 0.64), max(2.25, 1.44), 0.81
    assert value_loss(value, old, returns, 0.2).item() == pytest.approx((0.64 + 2.25 + 0.81) / 3)


def test_chunk_starts_cover_every_environment_without_crossing():
    plain = chunk_starts(2048, 128, 32, shifted=False)
    assert sorted(plain.tolist()) == list(range(0, 2048, 32))
    shifted = chunk_starts(2048, 128, 32, shifted=True)
    assert len(shifted) == 48 and all(s % 32 == 16 for s in shifted.tolist())
    assert all(s // 128 == (s + 31) // 128 for s in shifted.tolist())
    gen = torch.Generator().manual_seed(0)
    assert not torch.equal(chunk_starts(2048, 128, 32, False, gen), torch.arange(0, 2048, 32))


def test_rollout_layout_masks_and_stored_memories():
    torch.manual_seed(0)
    trainer = PPO(dataclasses.replace(SMALL, cell="gru", max_steps=5))
    exps = trainer.collect()
    frames = SMALL.frames_per_update
    assert exps.obs.shape == (frames, 7, 7, 3) and exps.memory.shape == (frames, 64)
    steps = SMALL.steps_per_env
    done = exps.done.view(4, steps)
    mask = exps.mask.view(4, steps)
    # environment-major: the mask of step t + 1 is 1 - done of step t, and 1 at the first step
    torch.testing.assert_close(mask[:, 1:], 1 - done[:, :-1])
    assert torch.all(mask[:, 0] == 1)
    assert torch.all(done[:, 4::5] == 1)  # max_steps=5: every fifth step ends an episode
    # the stored memory is the cell's output on the previous step (before the mask)
    memory = exps.memory.view(4, steps, 64)
    emb = trainer.model.embed(exps.obs.view(4, steps, 7, 7, 3)[:, 0])
    with torch.no_grad():
        _, after, _ = trainer.model.step(emb, memory[:, 0] * mask[:, 0, None])
    torch.testing.assert_close(memory[:, 1], after)
    # the loss rewrites the stored memories of later steps with the current model's
    with torch.no_grad():  # as after a gradient step: the stored memories are now stale
        for param in trainer.model.parameters():
            param.add_(0.05)
    starts = torch.tensor([0, steps])
    stale = exps.memory.clone()
    trainer.loss(exps, starts)
    idx = starts[None] + torch.arange(8)[:, None]
    with torch.no_grad():
        emb = trainer.model.embed(exps.obs[idx.flatten()]).view(8, 2, -1)
        _, mems, _ = trainer.model.unroll(emb, exps.memory[starts], exps.mask[idx])
    torch.testing.assert_close(exps.memory[idx[1:]], mems[:-1])
    assert not torch.allclose(stale[idx[1:]], mems[:-1])
    torch.testing.assert_close(exps.memory[starts], stale[starts])  # the starts stay
    trainer.close()


def _grads(cell: str, penalty: float, exps, trainer) -> list[torch.Tensor]:
    trainer.config = dataclasses.replace(trainer.config, gate_penalty=penalty)
    trainer.model.zero_grad()
    torch.manual_seed(5)  # the same gate noise for both penalties
    loss, _ = trainer.loss(exps, torch.tensor([0, 8, 16]))
    loss.backward()
    return [p.grad.clone() for p in trainer.model.parameters()]


@pytest.mark.parametrize("cell", ["lstm", "gru", "gatelord"])
def test_the_l0_term_changes_the_gradient_only_for_gatelord(cell):
    torch.manual_seed(3)
    trainer = PPO(dataclasses.replace(SMALL, cell=cell))
    exps = trainer.collect()
    memory = exps.memory.clone()
    without = _grads(cell, 0.0, exps, trainer)
    exps.memory.copy_(memory)
    with_l0 = _grads(cell, 0.01, exps, trainer)
    same = all(torch.equal(a, b) for a, b in zip(without, with_l0, strict=True))
    assert same == (cell != "gatelord")
    if cell == "gatelord":  # the heads do not see the gates; the gate network does
        names = [n for n, _ in trainer.model.named_parameters()]
        changed = {n for n, a, b in zip(names, without, with_l0, strict=True)
                   if not torch.equal(a, b)}
        assert "core.cells.0.gr_weights.0" in changed
        assert not any(n.startswith(("actor", "critic")) for n in changed)
    trainer.close()


def test_truncation_is_bootstrapped_with_the_final_value():
    rewards = {}
    for bootstrap in (False, True):
        torch.manual_seed(4)
        trainer = PPO(dataclasses.replace(SMALL, cell="lstm", max_steps=5,
                                          bootstrap_truncation=bootstrap))
        rewards[bootstrap] = trainer.collect().reward.view(4, SMALL.steps_per_env)
        trainer.close()
    diff = rewards[True] - rewards[False]
    cut = torch.zeros_like(diff, dtype=torch.bool)
    cut[:, 4::5] = True  # random agents rarely finish in 5 steps: these are truncations
    assert torch.all(diff[~cut] == 0)
    assert torch.all(diff[cut] != 0)


def _weights_after_one_update(cell: str, seed: int) -> list[torch.Tensor]:
    torch.manual_seed(seed)
    trainer = PPO(dataclasses.replace(SMALL, cell=cell, seed=seed))
    logs = trainer.train_step()
    trainer.close()
    assert all(torch.isfinite(torch.tensor(v)) for v in logs.values())
    return [p.detach().clone() for p in trainer.model.parameters()]


@pytest.mark.parametrize("cell", ["lstm", "gatelord"])
def test_the_same_seed_gives_the_same_weights(cell):
    a = _weights_after_one_update(cell, 0)
    b = _weights_after_one_update(cell, 0)
    c = _weights_after_one_update(cell, 1)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(a, c, strict=True))


def test_config_checks():
    with pytest.raises(ValueError, match="cell"):
        PPOConfig(cell="rnn")
    with pytest.raises(ValueError, match="recurrence"):
        PPOConfig(steps_per_env=100)
    assert PPOConfig().frames_per_update == 2048
