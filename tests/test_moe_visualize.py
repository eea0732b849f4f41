"""Fig. 5 pictures: the gate's expected assignment per pixel and per-expert renders."""

import torch

from moenerf.moe import MoEConfig, build_moe
from moenerf.moe.visualize import expected_assignment, gate_pictures
from moenerf.render import render_image, render_rays, segment_sum

from test_moe_helpers import dense_experts, settings

H = W = 6


def camera_rays():
    """A 6x6 pinhole looking at the origin from +z."""
    j, i = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    d = torch.stack([(i - W / 2) / 8, -(j - H / 2) / 8, -torch.ones_like(i)], -1).reshape(-1, 3)
    d = torch.nn.functional.normalize(d, dim=-1)
    o = torch.tensor([0.0, 0.0, 3.0]).expand_as(d).contiguous()
    return o, d


def view_renderer(step):
    o, d = camera_rays()

    def render_view(field):
        out = render_image(field, o, d, settings(step))
        return {"rgb": out["rgb"].reshape(H, W, 3), "opacity": out["opacity"].reshape(H, W)}

    return render_view


def test_expected_assignment_is_the_weighted_gate_along_each_ray():
    moe = build_moe(dense_experts(), MoEConfig(top_k=2, gate={"resolution": 8})).eval()
    with torch.no_grad():
        assign = expected_assignment(moe, view_renderer(moe.filter_step))
        o, d = camera_rays()
        out = render_rays(moe, o, d, settings(moe.filter_step))
        _, probs = moe.gate_and_density(out.samples.positions, out.samples.directions)
        direct = segment_sum(out.weights[:, None] * probs, out.samples.ray_ids, out.samples.num_rays)
    assert assign.shape == (H, W, 3)
    assert torch.allclose(assign.reshape(-1, 3), direct.clamp(0, 1), atol=1e-5)
    # the gate's probabilities sum to one, so the assignments sum to the opacity
    assert torch.allclose(assign.sum(-1).reshape(-1), out.opacity, atol=1e-5)
    assert out.opacity.max() > 0.5


def test_pictures_for_three_experts():
    moe = build_moe(dense_experts(), MoEConfig(top_k=2, gate={"resolution": 8})).eval()
    with torch.no_grad():
        pics = gate_pictures(moe, view_renderer(moe.filter_step))
    assert set(pics) == {"gate_expert0", "gate_expert1", "gate_expert2", "gate_assignment", "expert0", "expert1", "expert2"}
    for img in pics.values():
        assert img.shape == (H, W, 3) and img.min() >= 0 and img.max() <= 1
    assert torch.equal(pics["gate_expert1"][..., 0], pics["gate_assignment"][..., 1])  # slices of one tensor


def test_pictures_for_four_experts_use_a_colour_coded_argmax():
    experts = dense_experts(sizes=(5, 6, 8, 10))
    moe = build_moe(experts, MoEConfig(top_k=1, gate={"resolution": 8})).eval()
    with torch.no_grad():
        pics = moe.extra_images(view_renderer(moe.filter_step))
    assert "gate_argmax" in pics and "gate_assignment" not in pics
    assert {f"gate_expert{i}" for i in range(4)} <= set(pics) and "expert3" in pics
    assert pics["gate_argmax"].shape == (H, W, 3)
