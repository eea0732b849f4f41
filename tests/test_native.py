"""The native trilinear lookups (moenerf/fields/native) against the PyTorch path they replace.

Tolerances: both paths sum 8 weighted vertex values per point in float32 with the weights
formed in a different order, so outputs of size ~3 (init_std 1) differ by a few ulps -> atol
1e-5; a vertex's gradient sums up to a few hundred weighted terms in another order -> atol 1e-4
(the same bounds as tests/test_dense_grid.py against grid_sample)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from moenerf.fields import native
from moenerf.fields.encoding import DenseGrid, lookup_grids

needs_native = pytest.mark.skipif(native._compiler() is None, reason="no C compiler on this machine")


def _points(where: str, n: int = 3000) -> torch.Tensor:
    g = torch.Generator().manual_seed(3)
    xn = torch.rand(n, 3, generator=g) * 2 - 1
    if where == "inside":
        return xn
    if where == "beyond the faces":
        return xn * 1.8
    if where == "on the faces":
        face = torch.rand(n, 3, generator=g) < 1 / 3
        return torch.where(face, torch.sign(xn), xn)
    assert where == "with NaN"
    xn[::7, 1] = float("nan")
    return xn


def _torch_path(grid: DenseGrid, xn: torch.Tensor, g: torch.Tensor):
    lib, native._lib = native._lib, None  # what runs without the library
    try:
        grid.zero_grad(set_to_none=True)
        out = grid(xn)
        out.backward(g)
        return out.detach(), grid.grid.grad.clone()
    finally:
        native._lib = lib


@needs_native
def test_the_library_builds_where_a_compiler_is():
    assert native.available(), native.reason()
    assert native.reason() is None


@needs_native
@pytest.mark.parametrize("channels", [1, 4, 12, 5])  # 1, 4, 12 take unrolled loops; 5 the general one
@pytest.mark.parametrize("where", ["inside", "beyond the faces", "on the faces", "with NaN"])
def test_native_lookup_and_gradient_equal_the_torch_path(channels, where):
    torch.manual_seed(0)
    grid = DenseGrid(channels, (7, 5, 9), init_std=1.0)
    xn = _points(where)
    g = torch.randn(xn.shape[0], channels)
    assert native.applies(xn, grid.grid)
    out = grid(xn)
    out.backward(g)
    ref_out, ref_grad = _torch_path(grid, xn, g)
    torch.testing.assert_close(out, ref_out, rtol=0, atol=1e-5)
    torch.testing.assert_close(grid.grid.grad, ref_grad, rtol=0, atol=1e-4)
    if where == "with NaN":
        assert bool((out[::7] == 0).all())  # a NaN coordinate reads zero, as grid_sample's zero padding
    if where == "beyond the faces":
        far = (xn.abs() > 1 + 2.0 / 4).any(dim=-1)
        assert far.any() and bool((out[far] == 0).all())


@needs_native
def test_one_pass_for_two_grids_equals_two_lookups():
    # the same C code, the same sums in the same order per grid: equal, not merely close
    torch.manual_seed(1)
    dens, feat = DenseGrid(1, (6, 8, 5), init_std=1.0), DenseGrid(12, (6, 8, 5), init_std=1.0)
    xn = _points("on the faces")
    gd, gf = torch.randn(xn.shape[0], 1), torch.randn(xn.shape[0], 12)
    a, b = lookup_grids(xn, dens, feat)
    (a * gd).sum().add((b * gf).sum()).backward()
    fused = [a.detach(), b.detach(), dens.grid.grad.clone(), feat.grid.grad.clone()]
    dens.zero_grad(set_to_none=True)
    feat.zero_grad(set_to_none=True)
    a2, b2 = dens(xn), feat(xn)
    (a2 * gd).sum().add((b2 * gf).sum()).backward()
    for x, y in zip(fused, [a2.detach(), b2.detach(), dens.grid.grad, feat.grid.grad]):
        assert torch.equal(x, y)


def test_a_hooked_grid_is_called_as_a_module():
    # an evaluation's read record hooks the grid module: the one-pass lookup must not bypass it
    dens, feat = DenseGrid(1, (4, 4, 4)), DenseGrid(12, (4, 4, 4))
    seen = []
    handle = dens.register_forward_pre_hook(lambda mod, args: seen.append(args[0].shape[0]))
    try:
        lookup_grids(torch.zeros(10, 3), dens, feat)
    finally:
        handle.remove()
    assert seen == [10]


def test_coordinates_that_need_a_gradient_are_not_served():
    # the C pass gives no gradient for the coordinates: such lookups stay on the PyTorch path
    grid = DenseGrid(12, (4, 4, 4), init_std=1.0)
    assert not native.applies((torch.rand(50, 3) * 2 - 1).requires_grad_(), grid.grid)


def test_other_dtypes_take_the_torch_path():
    grid = DenseGrid(12, (4, 4, 4)).double()
    assert not native.applies(torch.zeros(3, 3, dtype=torch.float64), grid.grid)


def _probe(env: dict[str, str]) -> subprocess.CompletedProcess:
    code = ("import warnings, torch; warnings.simplefilter('always')\n"
            "from moenerf.fields import native\n"
            "from moenerf.fields.encoding import DenseGrid\n"
            "print(native.available(), native.reason())\n"
            "print(float(DenseGrid(12, (4, 4, 4), init_std=1.0)(torch.zeros(5, 3)).abs().sum() >= 0))\n")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **env})


def test_moenerf_native_0_keeps_the_torch_path():
    done = _probe({"MOENERF_NATIVE": "0"})
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == ["False disabled by MOENERF_NATIVE=0", "1.0"]


def test_a_failed_build_warns_once_and_falls_back(tmp_path):
    # a "compiler" that fails: the lookups still run, on the PyTorch path, and a warning says why
    fake = tmp_path / "cc-fails"
    fake.write_text("#!/bin/sh\n[ \"$1\" = --version ] && { echo fake 1.0; exit 0; }\necho 'fatal: no' >&2\nexit 1\n")
    fake.chmod(0o755)
    done = _probe({"CC": str(fake), "MOENERF_NATIVE_DIR": str(tmp_path / "lib")})
    assert done.returncode == 0, done.stderr
    first, second = done.stdout.splitlines()
    assert first.startswith("False building trilinear.c, render.c failed: cc-fails failed: fatal: no")
    assert second == "1.0"
    assert done.stderr.count("native kernels unavailable") == 1


@needs_native
def test_the_build_is_kept_and_reused(tmp_path):
    env = {"MOENERF_NATIVE_DIR": str(tmp_path)}
    assert _probe(env).stdout.startswith("True None")
    built = list(tmp_path.glob("libmoenerf_native-*.so"))
    assert len(built) == 1
    stamp = built[0].stat().st_mtime_ns
    assert _probe(env).stdout.startswith("True None")
    assert [p.stat().st_mtime_ns for p in tmp_path.glob("libmoenerf_native-*.so")] == [stamp]


@needs_native
def test_the_read_record_marks_the_same_boxes_in_c():
    # the same IEEE double operations in the same order on both paths: equal booleans
    from moenerf.moe.prune import DenseGridReads

    g = torch.Generator().manual_seed(4)
    xn = torch.rand(5000, 3, generator=g) * 2.4 - 1.2  # inside, near and beyond the faces
    xn[:, 0] = xn[:, 0] * 0.5 - 0.6  # x in [-1.2, 0]: the far half of the grid stays unread
    n = torch.tensor([6.0, 8.0, 5.0]) - 1
    on_vertex = torch.round((xn[:800] + 1) * 0.5 * n) / n * 2 - 1  # within float rounding of vertices
    xn = torch.cat([xn, on_vertex, torch.tensor([[float("nan"), 0.0, 0.0], [float("inf"), 0.1, 0.2], [1e30, 0.0, 0.0]])])
    records = []
    for use in (True, False):
        lib, native._lib = native._lib, (native._lib if use else None)
        try:
            reads = DenseGridReads(DenseGrid(1, (6, 8, 5)))
            reads.mark(xn[:3000])
            reads.mark(xn[3000:])
            records.append((reads._starts.clone(), reads.read.clone()))
        finally:
            native._lib = lib
    assert torch.equal(records[0][0], records[1][0]) and torch.equal(records[0][1], records[1][1])
    assert records[0][1].any() and not records[0][1].all()
