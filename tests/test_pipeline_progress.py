"""Pipeline progress: a live line on a terminal, plain periodic lines otherwise, the same fields."""

from __future__ import annotations

import io

import pytest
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
    # the equal-time control trains to a CPU budget: no step count ends it, so no "step 500/300"
    assert stage_total_steps({"train": {"steps": 300}, "eval_every_steps": 75, "base_steps": 450}) is None


# ---- stages run at once (jobs > 1): the workers' events on the parent's board ----------------------------
def _events(board: progress.Board, clock: Clock) -> None:
    board.event("begin", "pretrain/expert0", 2, 9, 100)
    board.event("begin", "pretrain/expert1", 3, 9, 200)
    for step in range(10, 101, 10):
        clock.t += 2.0  # expert0: 5 steps/s, expert1: 10 steps/s
        board.event("log", "pretrain/expert0", step, {"loss": 0.5, "psnr": 20.0})
        board.event("log", "pretrain/expert1", 2 * step, {"loss": 0.25, "psnr": 21.5})
    board.event("end", "pretrain/expert0")
    board.event("log", "pretrain/expert0", 100, {"loss": 0.5})  # a late event of a finished stage


def test_board_plain_lines_per_stage_every_n_seconds():
    out, clock = io.StringIO(), Clock()
    _events(progress.Board(out, live=False, every_s=5.0, clock=clock), clock)
    lines = out.getvalue().splitlines()
    assert lines[:2] == ["[stage 2/9 pretrain/expert0] started", "[stage 3/9 pretrain/expert1] started"]
    e0 = [ln for ln in lines[2:] if "expert0" in ln]
    e1 = [ln for ln in lines[2:] if "expert1" in ln]
    # each stage on its own clock: steps at t = 106, 112, 118 and its last step
    assert [ln.split("step ")[1].split("/")[0] for ln in e0] == ["30", "60", "90", "100"]
    assert [ln.split("step ")[1].split("/")[0] for ln in e1] == ["60", "120", "180", "200"]
    # 5 steps/s from the first report: 40 steps left at step 60 -> 8 s; expert1: 80 left at 10/s -> 8 s
    assert "[stage 2/9 pretrain/expert0]  step 60/100  ETA 8s  loss 0.5  PSNR 20.00 dB" in e0
    assert "[stage 3/9 pretrain/expert1]  step 120/200  ETA 8s  loss 0.25  PSNR 21.50 dB" in e1
    assert "\x1b" not in out.getvalue()


def test_board_live_block_has_one_line_per_running_stage_and_prints_above_it():
    out, clock = io.StringIO(), Clock()
    board = progress.Board(out, live=True, clock=clock, width=200)
    _events(board, clock)
    text = out.getvalue()
    last = text.rsplit("\x1b[2F", 1)[1]  # the last redraw: two lines up, then the block that is left
    assert "expert1]  step 200/200  ETA 0s" in last and "expert0" not in last
    assert last.endswith("PSNR 21.50 dB\n\x1b[J")  # one line left, the second erased
    with board.above():
        out.write("[pretrain/expert0] ran in 1.0 s\n")
    after = out.getvalue()[len(text):]
    assert after.startswith("\x1b[1F\x1b[J[pretrain/expert0] ran in 1.0 s\n\x1b[2K[stage 3/9 pretrain/expert1]")
    board.close()
    assert out.getvalue().endswith("\x1b[1F\x1b[J")


def test_board_lines_never_wrap_the_terminal():
    out, clock = io.StringIO(), Clock()
    board = progress.Board(out, live=True, clock=clock, width=30)
    board.event("begin", "finetune/top1_with_a_long_name", 7, 9, 100)
    rows = [r for r in out.getvalue().split("\x1b[2K")[1:]]
    assert rows and all(len(r.rstrip("\n").split("\x1b")[0]) <= 29 for r in rows)


def test_queue_reporter_sends_what_the_board_shows():
    import queue

    q, out, clock = queue.Queue(), io.StringIO(), Clock()
    with stage(progress.QueueReporter(q), 4, 9, {"name": "finetune/top1", "config": {"train": {"steps": 50}}}):
        tee(lambda step, rec: None)(25, {"loss": 0.125, "psnr": 30.0, "lr": 0.1})
    board = progress.Board(out, live=False, every_s=0.0, clock=clock)
    board.drain(q)
    assert out.getvalue().splitlines() == ["[stage 4/9 finetune/top1] started",
                                           "[stage 4/9 finetune/top1]  step 25/50  loss 0.125  PSNR 30.00 dB"]


def test_recorder_keeps_the_latest_step_and_eta():
    clock = Clock()
    rec = progress.Recorder(clock=clock)
    assert rec.snapshot() is None
    with stage(rec, 2, 5, _spec("pretrain/expert0", steps=100)):
        log = tee(lambda step, r: None)
        log(10, {"loss": 0.5})
        clock.t += 4.0
        log(30, {"loss": 0.25, "psnr": 25.0})  # 5 steps/s: 70 steps left -> 14 s
    snap = rec.snapshot(only_new=True)
    eta = snap.pop("eta_seconds")
    assert eta == pytest.approx(14.0, rel=1e-12, abs=0)  # (100 - 30) / (20 / 4): a few float divisions
    assert snap == {"stage": "pretrain/expert0", "index": 2, "count": 5, "step": 30, "total": 100, "loss": 0.25, "psnr": 25.0}
    assert rec.snapshot(only_new=True) is None and rec.snapshot()["step"] == 30


def test_what_a_worker_prints_goes_above_the_live_lines():
    import queue

    q, out, clock = queue.Queue(), io.StringIO(), Clock()
    board = progress.Board(out, live=True, clock=clock, width=200)
    board.event("begin", "pretrain/expert0", 2, 9, 100)
    stream = progress.QueueStream(q)
    stream.write("moenerf: resuming from ")
    stream.write("step 20 of 30\nsecond line\npartial")
    board.drain(q)
    text = out.getvalue()
    # the block (one line) is erased, the worker's lines printed, the block drawn again below them
    assert text.endswith("\x1b[1F\x1b[Jmoenerf: resuming from step 20 of 30\n\x1b[2K[stage 2/9 pretrain/expert0] started\n"
                         "\x1b[1F\x1b[Jsecond line\n\x1b[2K[stage 2/9 pretrain/expert0] started\n")
    assert "partial" not in text and not stream.isatty()


def test_board_finish_waits_for_a_late_start_then_drops_what_follows():
    """A stage served from the cache can return before its events cross the progress pipe: the
    board still shows its start and last step (up to the worker's own "end"), and an event of it
    arriving after that is dropped."""
    import queue
    import threading

    out = io.StringIO()
    board = progress.Board(out, live=False, every_s=0.0)
    q: queue.Queue = queue.Queue()

    def worker_events():
        q.put(("begin", "evaluate/top2", 7, 9, 20))
        q.put(("log", "evaluate/top2", 20, {"loss": 0.05, "psnr": 29.0}))
        q.put(("end", "evaluate/top2"))

    threading.Timer(0.05, worker_events).start()
    board.finish(q, "evaluate/top2")
    assert "[stage 7/9 evaluate/top2] started" in out.getvalue()
    assert "step 20/20" in out.getvalue()
    board.drain(q)
    q.put(("begin", "evaluate/top2", 7, 9, None))
    board.drain(q)
    assert out.getvalue().count("evaluate/top2") == 2  # its start and its last step, nothing later
    board.finish(q, "never/started", timeout_s=0.05)  # no start ever comes: bounded, not a hang
    assert "never/started" not in out.getvalue()
