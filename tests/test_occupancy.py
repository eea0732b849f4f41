"""The empty-space grid."""

import torch

from moenerf.occupancy import OccupancyGrid

AABB = torch.tensor([[-1.0, -1, -1], [1, 1, 1]])


def ball(x):
    return (x.norm(dim=-1) < 0.5).float() * 100.0


def test_update_marks_the_ball_and_dilates_by_one_voxel():
    grid = OccupancyGrid(AABB, 16)
    frac = grid.update(ball, step=0.05)
    ball_fraction = (4 / 3 * 3.14159 * 0.5**3) / 8
    assert ball_fraction < frac < 4 * ball_fraction
    inside = torch.tensor([[0.0, 0, 0], [0.4, 0, 0]])
    just_outside = torch.tensor([[0.55, 0, 0]])  # within one voxel (0.125) of the surface
    far = torch.tensor([[0.95, 0.95, 0.95]])
    assert grid.query(inside).all() and grid.query(just_outside).all() and not grid.query(far).any()


def test_points_outside_the_box_are_empty_and_state_round_trips():
    grid = OccupancyGrid(AABB, 8)
    assert not grid.query(torch.tensor([[1.5, 0, 0], [0, -1.01, 0]])).any()
    grid.update(ball, step=0.05)
    again = OccupancyGrid.from_state_dict(grid.state_dict())
    pts = torch.rand(500, 3) * 2 - 1
    assert torch.equal(grid.query(pts), again.query(pts))  # booleans from a state round trip: exact


def test_a_query_reads_the_voxel_of_each_point_on_faces_and_far_outside_too():
    aabb = torch.tensor([[-1.3, -1.2, -1.1], [1.2, 1.3, 1.4]])
    r = 8
    grid = OccupancyGrid(aabb, r)
    grid.occupied = torch.rand(r, r, r, generator=torch.Generator().manual_seed(0)) > 0.5
    x = torch.rand(2000, 3, generator=torch.Generator().manual_seed(1)) * 3.2 - 1.6
    x[:8] = aabb[1]  # the upper faces are inside: the last voxel
    x[8:16] = aabb[0]
    x[16, 0], x[17, 1], x[18, 2] = float("nan"), 1e12, -1e12
    want = []
    for p in x.tolist():  # one point at a time: the voxel that holds it, empty outside the box
        u = [(p[a] - float(aabb[0, a])) / (float(aabb[1, a]) - float(aabb[0, a])) for a in range(3)]
        if not all(0.0 <= v <= 1.0 for v in u):
            want.append(False)
            continue
        i, j, k = (min(int(v * r), r - 1) for v in u)
        want.append(bool(grid.occupied[i, j, k]))
    got = grid.query(x)
    # a point within float rounding of a voxel face may fall either side (float32 here, float64 above)
    u = (x - aabb[0]) / (aabb[1] - aabb[0]) * r
    near_face = ((u - u.round()).abs() < 1e-4).any(dim=-1)
    assert torch.equal(got[~near_face], torch.tensor(want)[~near_face])
    assert bool(got[:8].eq(grid.occupied[-1, -1, -1]).all()) and not bool(got[16:19].any())


def test_carving_empties_what_any_view_sees_as_background():
    from scenes import make_scene

    scene = make_scene(n_train=8, n_test=1, size=24)  # a ball of radius 0.6 at the origin
    split = scene.split("train")
    grid = OccupancyGrid(scene.aabb, 24)
    frac = grid.carve(split.c2w, split.alphas, split.focal)
    assert frac < 0.6
    assert grid.query(torch.tensor([[0.0, 0, 0], [0.5, 0, 0], [0, 0.5, 0]])).all()  # inside the ball
    assert not grid.query(torch.tensor([[0.95, 0.95, 0.95], [-0.95, 0.9, 0.9]])).any()
    # a density refresh cannot bring carved space back
    grid.update(lambda x: torch.full_like(x[:, 0], 100.0), step=0.05)
    assert not grid.query(torch.tensor([[0.95, 0.95, 0.95]])).any()


def test_carving_projects_through_the_principal_point():
    # One camera at z = 3 looking down -z with its principal point far off the image centre
    # (as NSVF / Tanks and Temples intrinsics may have it).  Only the pixels around (cx, cy)
    # see the object, so the optical axis -- which projects onto (cx, cy) -- must stay occupied,
    # and the point that projects onto the image centre must be carved.  Projecting through the
    # image centre instead (the old behaviour) would do the opposite.
    h = w = 32
    focal, (cx, cy) = 32.0, (10.0, 22.0)
    c2w = torch.eye(4)[None].clone()
    c2w[0, 2, 3] = 3.0
    alphas = torch.zeros(1, h, w)
    alphas[0, 20:24, 8:12] = 1.0  # rows (v) 20..23, columns (u) 8..11: around (cx, cy)
    grid = OccupancyGrid(AABB, 16)
    grid.carve(c2w, alphas, focal, principal=(cx, cy))
    axis = torch.tensor([[0.0, 0.0, z] for z in (-0.9, -0.3, 0.0, 0.4, 0.9)])
    assert grid.query(axis).all()
    # the world point seen at pixel (16, 16), the image centre, at depth 3 (z = 0)
    centre_ray = torch.tensor([[(16 - cx) * 3 / focal, -(16 - cy) * 3 / focal, 0.0]])
    assert not grid.query(centre_ray).any()
    # the default (principal None) is the image centre: then the same axis is carved
    centred = OccupancyGrid(AABB, 16)
    centred.carve(c2w, alphas, focal)
    assert not centred.query(axis).any()


def test_a_carving_is_reused_for_the_same_views_and_box_only(monkeypatch):
    from scenes import make_scene

    import moenerf.occupancy as occ

    scene = make_scene(n_train=6, n_test=1, size=20)
    split = scene.split("train")
    calls = []
    carve = OccupancyGrid.carve
    monkeypatch.setattr(OccupancyGrid, "carve", lambda self, *a, **k: calls.append(1) or carve(self, *a, **k))
    monkeypatch.setattr(occ, "_CARVINGS", occ.ObjectCache())
    first = occ.carved_grid(scene.aabb, 16, split, 0.02)
    assert len(calls) == 1 and 0 < float(first.occupied.float().mean()) < 1
    first.occupied[:] = False  # a trainer's refresh writes its own grid, not the kept carving
    again = occ.carved_grid(scene.aabb, 16, split, 0.02)
    assert len(calls) == 1
    fresh = OccupancyGrid(scene.aabb, 16)
    fresh.carve(split.c2w, split.alphas, split.focal, 0.02, split.principal)
    assert torch.equal(again.occupied, fresh.occupied) and torch.equal(again.carved, fresh.carved)
    occ.carved_grid(scene.aabb, 16, split, 0.05)  # another threshold
    occ.carved_grid(scene.aabb * 0.9, 16, split, 0.02)  # another box
    occ.carved_grid(scene.aabb, 12, split, 0.02)  # another resolution
    other = make_scene(n_train=6, n_test=1, size=20).split("train")  # equal views, another object
    occ.carved_grid(scene.aabb, 16, other, 0.02)
    assert len(calls) == 6  # each carved anew (the fresh grid above is the fifth call)


def test_the_kept_carvings_do_not_keep_a_split_alive():
    import gc
    import weakref

    from scenes import make_scene

    from moenerf.occupancy import ObjectCache

    cache = ObjectCache(kept=2)
    split = make_scene(n_train=2, n_test=1, size=8).split("train")
    cache.put(split, "k", 1)
    assert cache.get(split, "k") == 1 and cache.get(split, "other") is None
    ref = weakref.ref(split)
    del split
    gc.collect()
    assert ref() is None
    a, b, c = (make_scene(n_train=2, n_test=1, size=8).split("train") for _ in range(3))
    for i, s in enumerate((a, b, c)):
        cache.put(s, "k", i)
    assert cache.get(a, "k") is None and cache.get(b, "k") == 1 and cache.get(c, "k") == 2  # the last two kept
