"""What every `lvd` command does the same way: a reader that goes away ends it quietly, and the
shell completes its commands and options (argcomplete), run as the installed `lvd` is."""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from bridge.cli.main import build_parser

LVD = [sys.executable, "-m", "bridge.cli.main"]
GOLDEN = Path(__file__).resolve().parents[2] / "data" / "golden-demo"

pytestmark = pytest.mark.timeout(120)


def test_a_reader_that_goes_away_ends_the_command_quietly() -> None:
    # the pipe's read end closed before the command writes: every write fails with EPIPE
    r, w = os.pipe()
    os.close(r)
    proc = subprocess.run([*LVD, "log", "info", str(GOLDEN)], stdout=w, stderr=subprocess.PIPE, text=True, check=False)
    os.close(w)
    assert proc.returncode == 141, proc.stderr
    assert "Traceback" not in proc.stderr and "Errno 32" not in proc.stderr


def _complete(line: str) -> list[str]:
    """What the shell would offer after `line` (argcomplete's protocol: the answers on fd 8)."""
    env = {**os.environ, "_ARGCOMPLETE": "1", "_ARGCOMPLETE_IFS": "\n", "COMP_LINE": line, "COMP_POINT": str(len(line))}
    command = " ".join(shlex.quote(a) for a in LVD) + " 8>&1 1>/dev/null 9>/dev/null"
    proc = subprocess.run(["bash", "-c", command], env=env, capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    return [word.strip() for word in proc.stdout.split("\n") if word.strip()]


@pytest.mark.skipif(sys.platform != "linux", reason="argcomplete's fd protocol")
def test_the_shell_completes_commands_and_their_options() -> None:
    assert "demo" in _complete("lvd de")
    assert "--route" in _complete("lvd demo --ro")


def _parse(*words: str) -> argparse.Namespace:
    return build_parser(list(words)).parse_args(list(words))


def test_one_spelling_everywhere_and_the_old_ones_still_work_with_a_warning(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert _parse("bench", "--preset", "model-car").preset == "model-car"
    assert capsys.readouterr().err == ""
    assert _parse("bench", "--vehicle", "model-car").preset == "model-car"  # the old meaning of --vehicle here
    assert "--vehicle is deprecated, use --preset" in capsys.readouterr().err
    run = _parse("run", "--preset", "passenger-car", "--vehicle", "car7", "--zenoh-connect", "tcp/127.0.0.1:1")
    assert (run.preset, run.vehicle, run.zenoh_connect) == ("passenger-car", "car7", ["tcp/127.0.0.1:1"])
    old = _parse("run", "--vehicle-preset", "model-car", "--connect", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2")
    assert (old.preset, old.zenoh_connect) == ("model-car", ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"])
    err = capsys.readouterr().err
    assert "--vehicle-preset is deprecated, use --preset" in err and "--connect is deprecated" in err
    assert _parse("log", "recover", "a.mcap", "-o", "b.mcap").out == "b.mcap"
    assert _parse("log", "recover", "a.mcap", "--output", "b.mcap").out == "b.mcap"
    assert "--output is deprecated, use -o/--out" in capsys.readouterr().err
    assert _parse("demo", "-o", "x").out == Path("x")
    assert _parse("train", "all", "-o", "w", "--preset", "model-car").preset == "model-car"


def test_lists_are_comma_separated_and_space_separated_words_still_work() -> None:
    assert _parse("train", "dataset", "-o", "d", "--routes", "straight,s-bend").routes == ["straight", "s-bend"]
    assert _parse("train", "dataset", "-o", "d", "--routes", "straight", "s-bend").routes == ["straight", "s-bend"]
    play = _parse("replay", "play", "--topics", "camera,odometry", "--exclude", "route", "--", "LOG")
    assert (play.topics, play.exclude) == (["camera", "odometry"], ["route"])
    assert _parse("log", "export", "x.mcap", "--topics", "/a,/b", "/c").topics == ["/a", "/b", "/c"]
