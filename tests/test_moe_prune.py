"""||w||_0 after pruning unread grid entries: the pruned mixture renders identically."""

import pytest
import torch
from torch import nn

from moenerf.fields.base import Field
from moenerf.fields.encoding import DenseGrid
from moenerf.metrics.params import count_nonzero
from moenerf.moe import MoEConfig, build_moe, prune_unread
from moenerf.moe.prune import DenseGridReads
from moenerf.occupancy import OccupancyGrid
from moenerf.render import render_image

from test_moe_helpers import AABB, dense_experts, family_experts, rays, settings


def test_a_point_inside_a_cell_reads_its_eight_corners():
    grid = DenseGrid(2, (5, 5, 5))
    reads = DenseGridReads(grid)
    # cell (1, 2, 3): vertex coordinates u = (xn + 1) / 2 * 4
    u = torch.tensor([[1.3, 2.6, 3.1]])
    reads.mark(u / 4 * 2 - 1)
    marked = reads.read.nonzero().tolist()
    assert len(marked) == 8
    assert sorted(marked) == sorted([[1 + a, 2 + b, 3 + c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])


def test_marked_vertices_are_all_a_lookup_depends_on():
    grid = DenseGrid(1, (6, 7, 5), init_std=1.0)
    xn = torch.rand(50, 3) * 2.2 - 1.1  # some outside the box
    reads = DenseGridReads(grid)
    reads.mark(xn)
    before = grid(xn)
    reads.prune()
    assert torch.equal(grid(xn), before)  # exact: pruning must not change a read (same ops, same read entries)
    assert 0 < int(reads.read.sum()) < reads.read.numel()


def test_pruned_mixture_renders_identically_with_fewer_nonzeros():
    moe = build_moe(dense_experts(), MoEConfig(top_k=1, gate={"resolution": 8})).eval()
    o, d = rays(200)
    st = settings(moe.filter_step)
    with torch.no_grad():
        before = render_image(moe, o, d, st)
    nonzero = count_nonzero(moe)["nonzero"]
    report = prune_unread(moe, (o, d), st)
    with torch.no_grad():
        after = render_image(moe, o, d, st)
    # exact on purpose: pruning must not change a render (same ops on the same read entries)
    assert torch.equal(before["rgb"], after["rgb"]) and torch.equal(before["opacity"], after["opacity"])
    assert report["nonzero_before"] == nonzero
    assert report["nonzero_after"] == count_nonzero(moe)["nonzero"] < nonzero
    assert {"experts.0.density_grid", "experts.2.feature_grid", "gate.encoding"} <= set(report["grids"])
    assert not any(name.startswith("density_filter") for name in report["grids"])  # V_D is kept whole
    assert report["not_pruned"] == {} and report["rays"] == 200


def test_pruning_under_an_occupancy_grid_the_evaluator_would_rebuild():
    moe = build_moe(dense_experts(), MoEConfig(top_k=2, gate={"resolution": 8})).eval()
    o, d = rays(100)
    st = settings(moe.filter_step)
    occ = OccupancyGrid(moe.aabb, 12)
    occ.update(moe.skip_density, st.step_size, st.skip_threshold)
    with torch.no_grad():
        before = render_image(moe, o, d, st, occ)
    report = prune_unread(moe, (o, d), st, occupancy_resolution=12)
    rebuilt = OccupancyGrid(moe.aabb, 12)
    rebuilt.update(moe.skip_density, st.step_size, st.skip_threshold)  # V_D untouched: same grid
    assert torch.equal(rebuilt.occupied, occ.occupied)  # booleans from the same computation
    with torch.no_grad():
        after = render_image(moe, o, d, st, rebuilt)
    assert torch.equal(before["rgb"], after["rgb"])  # exact: pruning must not change a render
    assert report["nonzero_after"] < report["nonzero_before"]


class TableField(Field):
    """An expert whose parameters live in a module no tracker knows (reported as not pruned)."""

    family = "test-table"

    def __init__(self, aabb=AABB):
        super().__init__(aabb)
        self._init_kwargs = {"aabb": AABB}
        self.table = nn.Embedding(8, 4)

    def density(self, x):
        return self.table.weight[0, 0].abs() + 0 * x[:, 0]

    def forward(self, x, d):
        return torch.sigmoid(self.table.weight[0, 1:].expand(x.shape[0], 3)), self.density(x)

    def resolution(self):
        return {"voxel_grid": [4, 4, 4]}

    def flops_per_point(self):  # the mixture sizes its gate from its experts' cost
        return {"forward": 100.0, "density": 10.0}


def test_unknown_encodings_are_left_whole_and_reported():
    moe = build_moe([TableField(), TableField()], MoEConfig(top_k=1, gate={"resolution": 4}, filter={"init": "none"}))
    o, d = rays(10)
    report = prune_unread(moe, (o, d), settings(0.1, skip=0.0))
    assert report["not_pruned"] == {"experts.0.table": "Embedding", "experts.1.table": "Embedding"}


def test_bad_rays_are_named():
    moe = build_moe(dense_experts(), MoEConfig(top_k=1, gate={"resolution": 4}))
    with pytest.raises(TypeError, match="needs a Scene or"):
        prune_unread(moe, torch.zeros(3, 3), settings(0.1))


@pytest.mark.parametrize("family", ["tensorf", "hash"])
def test_factorized_and_hash_experts_prune_exactly(family):
    grid = "factorized" if family == "tensorf" else "hash"
    gate = {"grid": grid, "resolution": 6, "channels": 4, "hash_log2_size": 8}
    moe = build_moe(family_experts(family), MoEConfig(top_k=1, gate=gate, filter={"init": "highest"})).eval()
    o, d = rays(60)
    st = settings(moe.filter_step, skip=0.0)
    with torch.no_grad():
        before = render_image(moe, o, d, st)
    report = prune_unread(moe, (o, d), st)
    with torch.no_grad():
        after = render_image(moe, o, d, st)
    assert report["verified"] is True and report["not_pruned"] == {}
    assert torch.equal(before["rgb"], after["rgb"])  # exact: pruning must not change a render
    assert report["nonzero_after"] < report["nonzero_before"]
    assert "gate.encoding" in report["grids"]


def test_a_missed_read_is_caught_and_rolled_back(monkeypatch):
    from moenerf.moe import prune as prune_module

    monkeypatch.setattr(prune_module, "FAMILY_SHARED_STENCILS", {})  # forget that app_vm reads via density_vm
    moe = build_moe(family_experts("tensorf"), MoEConfig(top_k=1, gate={"resolution": 4})).eval()
    o, d = rays(40)
    st = settings(moe.filter_step, skip=0.0)
    state = {k: v.clone() for k, v in moe.state_dict().items()}
    report = prune_unread(moe, (o, d), st)
    assert report["verified"] is False and report["nonzero_after"] == report["nonzero_before"]
    assert all(torch.equal(v, state[k]) for k, v in moe.state_dict().items())  # a rollback restores the copy


def _reads_by_brute_force(shape, xn):
    """Every candidate vertex {a, a+1, b} per axis of every point, as the marking reads them."""
    from moenerf.moe.prune import READ_TOLERANCE

    read = torch.zeros(shape, dtype=torch.bool)
    n = torch.tensor(shape)
    for p in xn[torch.isfinite(xn).all(dim=-1)]:
        u = (p.double() + 1.0) * 0.5 * (n - 1).double()
        a = torch.floor(u - READ_TOLERANCE).long()
        b = torch.floor(u + READ_TOLERANCE).long() + 1
        axes = [sorted({int(a[i]), int(a[i]) + 1, int(b[i])}) for i in range(3)]
        for x in axes[0]:
            for y in axes[1]:
                for z in axes[2]:
                    if 0 <= x < shape[0] and 0 <= y < shape[1] and 0 <= z < shape[2]:
                        read[x, y, z] = True
    return read


def test_marking_equals_every_candidate_vertex_near_faces_edges_and_outside():
    shape = (6, 7, 5)
    grid = DenseGrid(1, shape)
    g = torch.Generator().manual_seed(3)
    xn = torch.rand(300, 3, generator=g) * 2.4 - 1.2  # some outside the box
    # points on and within the tolerance of vertex planes (3 vertices on that axis), and on the box's faces
    n = torch.tensor(shape, dtype=torch.float32)
    on_plane = torch.randint(0, 7, (200, 3), generator=g).float().minimum(n - 1) / (n - 1) * 2 - 1
    on_plane += (torch.rand(200, 3, generator=g) - 0.5) * 2e-4
    xn = torch.cat([xn, on_plane, torch.tensor([[float("nan"), 0.0, 0.0], [-1.0, 1.0, -1.0]])])
    reads = DenseGridReads(grid)
    reads.mark(xn[:250])
    reads.mark(xn[250:])  # marks accumulate
    assert torch.equal(reads.read, _reads_by_brute_force(shape, xn))


def test_pruning_from_recorded_view_renders_equals_pruning_by_its_own_render():
    import copy

    from moenerf.moe.prune import ReadRecorder, prune_recorded

    moe = build_moe(dense_experts(), MoEConfig(top_k=2, gate={"resolution": 8})).eval()
    st = settings(moe.filter_step)
    o, d = rays(300)
    twin = copy.deepcopy(moe)
    recorder = ReadRecorder(moe)
    with torch.no_grad(), recorder:  # two "views", rendered one by one as the evaluator does
        views = [(o[s], d[s], render_image(moe, o[s], d[s], st)) for s in (slice(0, 120), slice(120, 300))]
    assert recorder.seconds > 0
    reads = recorder.moved_to(twin)

    def again():
        return [render_image(twin, vo, vd, st) for vo, vd, _ in views]

    recorded = prune_recorded(twin, reads, [out for _, _, out in views], again, o.shape[0])
    own = prune_unread(moe, (o, d), st)
    assert recorded["verified"] is True and own["verified"] is True
    assert recorded["nonzero_after"] == own["nonzero_after"] < recorded["nonzero_before"]
    assert recorded["grids"] == own["grids"]
    # the pruned copy renders the views as the evaluator saw them
    for (vo, vd, out), new in zip(views, again()):
        assert torch.equal(out["rgb"], new["rgb"])


def test_spread_picks_evenly_from_the_first_to_the_last():
    from moenerf.evaluate import spread

    items = list(range(10))
    assert spread(items, 4) == [0, 3, 6, 9]
    assert spread(items, 2) == [0, 9] and spread(items, 1) == [0]
    assert spread(items, 0) == [] and spread([], 3) == []
    assert spread(items, 10) == items and spread(items, 50) == items


def _evaluated_mixture(family: str, check_views: int, tmp_path):
    from moenerf.config import EvalConfig
    from moenerf.evaluate import evaluate_field

    from scenes import make_scene

    experts = dense_experts() if family == "dense" else family_experts(family)
    moe = build_moe(experts, MoEConfig(top_k=1, gate={"resolution": 4}))
    scene = make_scene(n_train=2, n_test=5, size=8)
    cfg = EvalConfig(write_renders=False, occupancy_resolution=0, check_views=check_views)
    return evaluate_field(moe, scene, cfg, tmp_path)


def test_the_evaluator_checks_pruning_on_a_spot_check_of_its_views(tmp_path):
    checked = _evaluated_mixture("dense", 2, tmp_path)["moe"]["pruning"]
    assert checked["verified"] is True and checked["verified_views"] == 2
    assert checked["nonzero_after"] < checked["nonzero_before"]
    unchecked = _evaluated_mixture("dense", 0, tmp_path)["moe"]["pruning"]
    assert unchecked["verified"] is None and unchecked["verified_views"] == 0
    assert unchecked["nonzero_after"] == checked["nonzero_after"]  # the reads of every view, checked or not


def test_the_spot_check_still_catches_a_missed_read_and_undoes_pruning(monkeypatch, tmp_path):
    from moenerf.moe import prune as prune_module

    monkeypatch.setattr(prune_module, "FAMILY_SHARED_STENCILS", {})  # forget that app_vm reads via density_vm
    report = _evaluated_mixture("tensorf", 2, tmp_path)["moe"]["pruning"]
    assert report["verified"] is False and report["verified_views"] == 2
    assert report["nonzero_after"] == report["nonzero_before"]
