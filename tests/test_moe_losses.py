"""Sec. 3.5: L_aux (Eq. 10), L_rw-aux (Eq. 11) and the resolution weights (Eq. 12)."""

import math

import pytest
import torch

from moenerf.moe.losses import expert_counts, load_balance_loss, resolution_weights
from moenerf.moe.router import top_k


def test_paper_weights_are_the_geometric_progression_of_eq_12():
    assert torch.allclose(resolution_weights(3, "paper"), torch.tensor([1.0, math.sqrt(3.0), 3.0], dtype=torch.float64))
    w5 = resolution_weights(5, "paper")
    assert torch.allclose(w5, torch.tensor([5 ** (i / 4) for i in range(5)], dtype=torch.float64))
    assert torch.allclose(w5, torch.tensor([1.0, 1.4953, 2.2361, 3.3437, 5.0], dtype=torch.float64), atol=1e-4)
    assert resolution_weights(1, "paper").tolist() == [1.0]


def test_authors_weights_are_the_released_list_truncated():
    assert resolution_weights(5, "authors").tolist() == [1.0, 1.5, 2.23, 3.0, 35.0]
    assert resolution_weights(3, "authors").tolist() == [1.0, 1.5, 2.23]
    with pytest.raises(ValueError, match="cannot weight 6 experts"):
        resolution_weights(6, "authors")


def test_uniform_weights_and_bad_scheme():
    assert resolution_weights(4, "uniform").tolist() == [1.0] * 4
    with pytest.raises(ValueError, match="unknown aux-loss weight scheme 'geometric'"):
        resolution_weights(3, "geometric")


def test_perfect_balance_gives_one():
    m, n = 4, 400
    probs = torch.full((n, m), 1.0 / m)
    counts = torch.full((m,), n // m)
    assert load_balance_loss(probs, counts).item() == pytest.approx(1.0)


def test_balanced_top2_gives_k_with_the_paper_normaliser_and_one_over_k_with_the_authors():
    m, n, k = 4, 400, 2
    probs = torch.full((n, m), 1.0 / m)
    counts = torch.full((m,), k * n // m)
    assert load_balance_loss(probs, counts, normalizer="batch", k=k).item() == pytest.approx(2.0)
    assert load_balance_loss(probs, counts, normalizer="k_batch", k=k).item() == pytest.approx(0.5)


def test_total_imbalance_tends_to_m():
    m, n = 5, 300
    probs = torch.zeros(n, m)
    probs[:, 2] = 1.0
    counts = torch.tensor([0, 0, n, 0, 0])
    assert load_balance_loss(probs, counts).item() == pytest.approx(float(m))
    # a softmax that is merely very confident approaches M from below
    logits = torch.zeros(n, m)
    logits[:, 2] = 12.0
    soft = torch.softmax(logits, -1)
    _, idx = top_k(soft, 1)
    value = load_balance_loss(soft, expert_counts(idx, m)).item()
    assert m * 0.999 < value < m


def test_resolution_weights_scale_each_experts_term():
    probs = torch.tensor([[0.7, 0.2, 0.1], [0.1, 0.6, 0.3]])
    counts = torch.tensor([1, 1, 0])
    w = torch.tensor([1.0, 2.0, 4.0])
    m_i = probs.sum(0)
    expected = 3 / 2**2 * float((counts * m_i * w).sum())
    assert load_balance_loss(probs, counts, w).item() == pytest.approx(expected)


def test_empty_batch_is_zero_finite_and_differentiable():
    logits = torch.zeros(0, 3, requires_grad=True)
    loss = load_balance_loss(torch.softmax(logits, -1), torch.zeros(3, dtype=torch.long))
    assert loss.item() == 0.0 and torch.isfinite(loss)
    loss.backward()
    assert logits.grad.shape == (0, 3)


def test_empty_experts_are_finite():
    probs = torch.softmax(torch.randn(50, 4), -1)
    counts = torch.tensor([50, 0, 0, 0])
    loss = load_balance_loss(probs, counts, resolution_weights(4))
    assert torch.isfinite(loss) and loss.item() > 0


def test_gradient_reaches_the_gate_logits_through_m_i_only():
    logits = torch.randn(64, 3, requires_grad=True)
    probs = torch.softmax(logits, -1)
    _, idx = top_k(probs, 2)
    counts = expert_counts(idx, 3)
    assert not counts.requires_grad  # c_i are hard counts
    load_balance_loss(probs, counts, resolution_weights(3), k=2).backward()
    assert logits.grad.abs().sum() > 0 and torch.isfinite(logits.grad).all()


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="unknown aux-loss normalizer"):
        load_balance_loss(torch.ones(2, 2) / 2, [1, 1], normalizer="tokens")
    with pytest.raises(ValueError, match="counts must have 2 entries"):
        load_balance_loss(torch.ones(2, 2) / 2, [1, 1, 0])
    with pytest.raises(ValueError, match=r"probs must be \[N, M\]"):
        load_balance_loss(torch.ones(4), [1])
