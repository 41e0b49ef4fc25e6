"""The one progress reporter: a bar on a terminal, plain rate-bounded lines into a pipe, nothing
under -q, and every line to a caller's own `report`."""

from __future__ import annotations

import contextlib
import io
import re
import subprocess
import sys
from pathlib import Path

from rich.console import Console

from bridge.cli.main import main
from vehicle.progress import Progress, set_quiet


def _lines(total: int, console: Console, **kw: object) -> str:
    with Progress("work", total, console=console, **kw) as progress:  # type: ignore[arg-type]
        for k in range(total):
            progress.advance(line=f"[work {k + 1}/{total}] item {k}")
        progress.say("work: done")
    return console.file.getvalue()  # type: ignore[attr-defined]


def test_piped_output_is_plain_lines_with_the_counts_at_a_bounded_rate() -> None:
    out = io.StringIO()
    text = _lines(100, Console(file=out), every=0.1, period_s=1e9)
    lines = text.splitlines()
    # the first, one per 10 % and the last; the summary line unthrottled
    assert lines[0] == "[work 1/100] item 0" and lines[-2] == "[work 100/100] item 99" and lines[-1] == "work: done"
    assert len(lines) == 12, lines
    assert "\x1b" not in text and "━" not in text  # no terminal codes, no bar


def test_a_terminal_gets_a_bar() -> None:
    out = io.StringIO()
    text = _lines(3, Console(file=out, force_terminal=True, width=120))
    assert "━" in text and "3/3" in text  # rich's bar and its count
    assert "[work 3/3] item 2" in text and "work: done" in text  # the status text is no markup


def test_quiet_prints_nothing() -> None:
    for console in (Console(file=io.StringIO()), Console(file=io.StringIO(), force_terminal=True)):
        assert _lines(5, console, quiet=True) == ""
    set_quiet(True)
    try:
        assert _lines(5, Console(file=io.StringIO(), force_terminal=True)) == ""
    finally:
        set_quiet(False)


def test_a_report_callable_gets_every_line() -> None:
    got: list[str] = []
    with Progress("work", 50, report=got.append) as progress:
        for k in range(50):
            progress.advance(line=f"line {k}")
    assert got == [f"line {k}" for k in range(50)]


GOLDEN = Path(__file__).resolve().parents[1] / "data" / "golden-demo"


def test_the_cli_pipes_plain_progress_lines_and_q_silences_them(tmp_path: Path) -> None:
    export = ["log", "export", str(GOLDEN), "-o", str(tmp_path / "csv")]
    piped = subprocess.run([sys.executable, "-m", "bridge.cli.main", *export], capture_output=True, text=True,
                           timeout=100, check=True)  # fmt: skip
    assert re.search(r"^lvd log export: [0-9]+ message\(s\) read, done$", piped.stderr, re.MULTILINE), piped.stderr
    assert "\x1b" not in piped.stderr
    for quiet in (["-q", *export], [*export, "-q"], [*export[:2], "--quiet", *export[2:]]):
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            assert main(quiet) == 0
        assert err.getvalue() == "", (quiet, err.getvalue())
