"""The one-line message helpers every layer shares."""

from moenerf.text import exception_line, one_line


def test_one_line_collapses_every_run_of_whitespace():
    assert one_line("bad\n  header:\tfile x.exr \n") == "bad header: file x.exr"
    assert one_line(3) == "3"


def test_exception_line_names_the_type_and_keeps_the_first_line():
    assert exception_line(ValueError("first\nsecond")) == "ValueError: first"
    assert exception_line(KeyError()) == "KeyError: "
    assert len(exception_line(RuntimeError("x" * 5000))) == 1000
    assert len(exception_line(RuntimeError("x" * 50), limit=20)) == 20
