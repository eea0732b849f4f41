"""||w||_0 counting, the per-point MLP FLOP formula against torch's FlopCounterMode, FlopMeter."""

from __future__ import annotations

import importlib.util
import json
import threading
from pathlib import Path

import pytest
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from moenerf.cost import FlopMeter, mlp_flops, record
from moenerf.fields.base import Field
from moenerf.fields.encoding import MLP
from moenerf.metrics.params import PARAMETER_CONVENTION, count_nonzero


class ToyField(Field):
    """A grid parameter, an MLP and an occupancy-like buffer: enough to see what counts."""

    family = "toy"

    def __init__(self) -> None:
        super().__init__(aabb=[[-1, -1, -1], [1, 1, 1]])
        self.grid = nn.Parameter(torch.ones(1, 2, 3, 3, 3))
        self.mlp = MLP([5, 4, 3])
        self.register_buffer("mask", torch.ones(3, 3, 3, dtype=torch.bool))


# ---- ||w||_0 ------------------------------------------------------------------------------------------
def test_count_nonzero_counts_parameters_not_buffers():
    f = ToyField()
    with torch.no_grad():
        f.grid[0, 0].zero_()  # 27 of 54 entries
        f.mlp[0].weight[0].zero_()  # 5 of 20
        f.mlp[0].bias.fill_(0.5)
    out = count_nonzero(f)
    total = 54 + (5 * 4 + 4) + (4 * 3 + 3)
    assert out["total"] == total == f.num_parameters()
    nz_mlp = int((f.mlp[0].weight != 0).sum() + 4 + (f.mlp[2].weight != 0).sum() + (f.mlp[2].bias != 0).sum())
    assert out["nonzero"] == 27 + nz_mlp
    assert set(out["tensors"]) == {"grid", "mlp.0.weight", "mlp.0.bias", "mlp.2.weight", "mlp.2.bias"}
    assert out["tensors"]["grid"] == {"shape": [1, 2, 3, 3, 3], "total": 54, "nonzero": 27}
    assert "mask" not in out["tensors"] and "aabb" not in out["tensors"]
    assert out["convention"] == PARAMETER_CONVENTION
    json.dumps(out)


def test_the_field_decides_which_tensors_count():
    class OnlyGrid(ToyField):
        def counted_tensors(self):
            return {"grid": self.grid, "mask": self.mask}

    out = count_nonzero(OnlyGrid())
    assert set(out["tensors"]) == {"grid", "mask"}
    assert out["total"] == 54 + 27 and out["nonzero"] == 54 + 27


def test_results_json_records_the_count_of_every_tensor(tmp_path):
    from moenerf.evaluate import EvalConfig, evaluate_field
    from moenerf.fields import build_field
    from scenes import make_scene

    field = build_field("dense", aabb=[[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], num_voxels=6**3)
    with torch.no_grad():
        field.density_grid.grid[:, 0].zero_()  # the first x-slab: some zeros, so "nonzero" differs from "total"
    cfg = EvalConfig(max_images=1, write_renders=False, occupancy_resolution=0)
    evaluate_field(field, make_scene(n_train=1, n_test=1, size=4), cfg, out_dir=tmp_path)
    results = json.loads((tmp_path / "results.json").read_text())
    by_tensor = results["cost"]["parameters_by_tensor"]
    assert by_tensor and by_tensor == count_nonzero(field)["tensors"]
    assert sum(v["nonzero"] for v in by_tensor.values()) == results["metrics"]["nonzero_parameters"]
    assert by_tensor["density_grid.grid"]["nonzero"] < by_tensor["density_grid.grid"]["total"]


def test_count_nonzero_rejects_what_is_not_a_field():
    with pytest.raises(TypeError, match="needs a field"):
        count_nonzero([torch.ones(3)])


# ---- FLOPs: formula vs torch's counter -----------------------------------------------------------------
@pytest.mark.parametrize("widths", [[5, 4, 3], [39, 128, 128, 3], [27, 64, 64, 64, 1]])
@pytest.mark.parametrize("points", [1, 257])
def test_mlp_flops_matches_flop_counter_mode(widths, points):
    mlp = MLP(widths)
    x = torch.randn(points, widths[0])
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        mlp(x)
    assert counter.get_total_flops() == mlp_flops(widths) * points


# ---- FlopMeter ----------------------------------------------------------------------------------------
def test_record_outside_a_meter_is_a_no_op():
    record("nobody", 10, 5.0)  # must not raise nor leak into a later meter
    with FlopMeter() as meter:
        pass
    assert meter.total_flops == 0.0 and dict(meter.points) == {}


def test_meter_accumulates_by_component():
    with FlopMeter() as meter:
        record("expert0", 100, 10.0)
        record("gate", 50, 4.0)
        record("expert0", 20, 10.0)
    record("expert0", 1000, 1.0)  # after exit: not counted
    assert dict(meter.points) == {"expert0": 120, "gate": 50}
    assert dict(meter.flops) == {"expert0": 1200.0, "gate": 200.0}
    assert meter.total_flops == 1400.0
    assert meter.summary() == {
        "total_flops": 1400.0,
        "by_component": {"expert0": {"points": 120, "flops": 1200.0}, "gate": {"points": 50, "flops": 200.0}},
    }


def test_nested_meters_restore_the_previous_one():
    with FlopMeter() as outer:
        record("a", 1, 1.0)
        with FlopMeter() as inner:
            record("b", 2, 1.0)
        record("a", 3, 1.0)
    assert dict(outer.points) == {"a": 4}
    assert dict(inner.points) == {"b": 2}
    record("c", 1, 1.0)
    assert "c" not in outer.points and "c" not in inner.points


def test_meter_is_per_thread():
    with FlopMeter() as meter:
        t = threading.Thread(target=record, args=("other-thread", 7, 1.0))
        t.start()
        t.join()
        record("here", 1, 1.0)
    assert dict(meter.points) == {"here": 1}


# ---- bench helpers import and run ----------------------------------------------------------------------
def test_bench_common_helpers_run():
    path = Path(__file__).resolve().parents[1] / "bench" / "_common.py"
    spec = importlib.util.spec_from_file_location("bench_common", path)
    common = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(common)
    assert common.matmul_ceiling_gflops(n=32, repeats=2) > 0.0
    assert common.peak_rss_mib() > 1.0
    with common.Timer() as t:
        sum(range(1000))
    assert t.seconds >= 0.0
    text = common.format_table([{"scene": "lego", "psnr": 31.25}, {"scene": "ship", "psnr": None, "n": 3}], "T")
    lines = text.splitlines()
    assert lines[0] == "T" and lines[1].split() == ["scene", "psnr", "n"]
    assert lines[3].split() == ["lego", "31.25", "-"] and lines[4].split() == ["ship", "-", "3"]
    with pytest.raises(ValueError, match="n >= 1"):
        common.matmul_ceiling_gflops(n=0)
