"""Sec. 3.4: top-k (Eq. 8), sparse dispatch and the combine (Eq. 9)."""

import pytest
import torch

from moenerf.moe.router import Combiner, dispatch, top_k


def test_top_k_picks_the_largest_in_descending_order():
    probs = torch.tensor([[0.1, 0.6, 0.3], [0.5, 0.2, 0.3]])
    values, idx = top_k(probs, 2)
    assert idx.tolist() == [[1, 2], [0, 2]]
    assert torch.equal(values, torch.tensor([[0.6, 0.3], [0.5, 0.3]]))


def test_ties_prefer_the_lower_expert_index_every_time():
    probs = torch.full((1000, 4), 0.25)
    for _ in range(3):
        _, idx = top_k(probs, 2)
        assert (idx == torch.tensor([0, 1])).all()
    _, idx = top_k(torch.tensor([[0.4, 0.2, 0.4], [0.2, 0.4, 0.4]]), 1)
    assert idx.flatten().tolist() == [0, 1]


def test_k_equal_m_selects_every_expert_in_order():
    probs = torch.softmax(torch.randn(5, 3), -1)
    values, idx = top_k(probs, 3)
    assert torch.equal(values, probs) and (idx == torch.arange(3)).all()


def test_renormalised_top_k_sums_to_one_and_k1_is_one():
    probs = torch.softmax(torch.randn(20, 4), -1)
    values, _ = top_k(probs, 2, renormalize=True)
    assert torch.allclose(values.sum(-1), torch.ones(20))
    values1, _ = top_k(probs, 1, renormalize=True)
    assert torch.allclose(values1, torch.ones(20, 1))


def test_k_out_of_range_is_named():
    with pytest.raises(ValueError, match="k must be between 1 and the number of experts"):
        top_k(torch.ones(2, 3) / 3, 4)
    with pytest.raises(ValueError, match="k must be between 1"):
        top_k(torch.ones(2, 3) / 3, 0)


def test_dispatch_gives_each_expert_exactly_its_points_in_order():
    probs = torch.softmax(torch.randn(200, 4), -1)
    values, idx = top_k(probs, 2)
    routed = dispatch(values, idx, 4)
    assert sum(routed.counts) == 400
    for i in range(4):
        pts, w = routed.expert(i)
        expected = (idx == i).any(-1).nonzero().squeeze(1)
        assert torch.equal(pts, expected)  # ascending, each point once
        assert torch.equal(w, probs[expected, i])


def test_dispatch_with_an_empty_expert():
    values = torch.ones(6, 1)
    idx = torch.zeros(6, 1, dtype=torch.long)
    routed = dispatch(values, idx, 3)
    assert routed.counts == [6, 0, 0]
    pts, w = routed.expert(2)
    assert pts.numel() == 0 and w.numel() == 0


def test_dispatch_k_equal_m_needs_no_index():
    probs = torch.softmax(torch.randn(7, 3), -1)
    routed = dispatch(*top_k(probs, 3), 3)
    assert routed.counts == [7, 7, 7]
    pts, w = routed.expert(1)
    assert pts is None and torch.equal(w, probs[:, 1])


def test_density_combine_is_the_weighted_sum_of_eq_9():
    comb = Combiner(4, "density", None, torch.float32, "cpu")
    comb.add(torch.tensor([0, 2]), torch.tensor([0.5, 0.25]), torch.tensor([2.0, 4.0]), torch.ones(2, 3))
    comb.add(torch.tensor([2, 3]), torch.tensor([0.5, 1.0]), torch.tensor([1.0, 3.0]), torch.full((2, 3), 0.5))
    assert torch.allclose(comb.sigma(), torch.tensor([1.0, 0.0, 1.5, 3.0]))
    assert torch.allclose(comb.rgb[:, 0], torch.tensor([0.5, 0.0, 0.5, 0.5]))


def test_alpha_combine_mixes_alpha_over_one_step():
    step = 0.1
    comb = Combiner(1, "alpha", step, torch.float64, "cpu")
    s1, s2, g1, g2 = 3.0, 20.0, 0.6, 0.4
    comb.add(torch.tensor([0]), torch.tensor([g1]), torch.tensor([s1], dtype=torch.float64), torch.zeros(1, 3))
    comb.add(torch.tensor([0]), torch.tensor([g2]), torch.tensor([s2], dtype=torch.float64), torch.zeros(1, 3))
    alpha = lambda s: 1 - torch.exp(torch.tensor(-s * step, dtype=torch.float64))  # noqa: E731
    mixed = g1 * alpha(s1) + g2 * alpha(s2)
    assert torch.allclose(1 - torch.exp(-comb.sigma() * step), mixed.reshape(1))
    with pytest.raises(ValueError, match="needs a positive sampling step"):
        Combiner(1, "alpha", None, torch.float32, "cpu")


def test_alpha_combine_of_an_opaque_point_stays_finite():
    comb = Combiner(1, "alpha", 0.1, torch.float32, "cpu")
    comb.add(torch.tensor([0]), torch.tensor([1.0]), torch.tensor([1e30]))
    sigma = comb.sigma()
    assert torch.isfinite(sigma).all()
    # and still opaque: alpha over the step within float32 rounding of 1 (sigma = 0 would fail)
    assert float(-torch.expm1(-sigma * 0.1)) >= 1 - 1e-6
