"""Pipeline progress: a live line on a terminal, plain periodic lines otherwise, the same fields."""

from __future__ import annotations

import io
from types import SimpleNamespace

from pipelines import progress
from pipelines.progress import Reporter, stage, stage_total_steps, tee


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _spec(name="finetune/top1", steps=100, extra=None):
    cfg = {"train": {"steps": steps}, **({"extra_steps": extra} if extra else {})}
    return SimpleNamespace(name=name, config=cfg)


def _drive(reporter: Reporter, clock: Clock) -> list[int]:
    seen = []
    with stage(reporter, 3, 9, _spec()):
        log = tee(lambda step, rec: seen.append(step))
        for step in range(10, 101, 10):
            clock.t += 2.0  # 10 steps per 2 s: 5 steps/s
            log(step, {"loss": 0.5 / step, "psnr": 20.0 + step / 10})
    return seen


def test_plain_lines_every_n_seconds_with_stage_step_eta_loss_psnr():
    out, clock = io.StringIO(), Clock()
    seen = _drive(Reporter(out, live=False, every_s=5.0, clock=clock), clock)
    assert seen == list(range(10, 101, 10))  # the stage's own callback still gets every record
    lines = out.getvalue().splitlines()
    assert lines[0] == "[stage 3/9 finetune/top1] started"
    # one line per >= 5 s (steps 30, 60, 90 at t = 106, 112, 118) and always the last step
    assert [ln.split("step ")[1].split("/")[0] for ln in lines[1:]] == ["30", "60", "90", "100"]
    # 5 steps/s measured from the first report: 40 steps left at step 60 -> 8 s
    assert "step 60/100  ETA 8s  loss 0.008333  PSNR 26.00 dB" in lines[2]
    assert "\r" not in out.getvalue()


def test_live_line_is_rewritten_in_place_and_cleared_at_the_end():
    out, clock = io.StringIO(), Clock()
    _drive(Reporter(out, live=True, clock=clock), clock)
    text = out.getvalue()
    assert "\n" not in text and text.count("\r") >= 11  # started + 10 steps + the clearing
    assert text.endswith("\r") and "step 100/100  ETA 0s" in text


def test_without_a_current_stage_tee_is_the_callback_itself():
    def f(step, rec):
        return None

    assert tee(f) is f and progress._CURRENT is None
    with stage(None, 1, 1, _spec()):
        assert tee(f) is f


def test_the_baseline_continues_its_experts_steps():
    assert stage_total_steps({"train": {"steps": 20}, "extra_steps": 10}) == 30
    assert stage_total_steps({"model": "top1"}) is None
