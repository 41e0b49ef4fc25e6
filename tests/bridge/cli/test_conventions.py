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

from bridge.cli.main import build_parser, main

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


def _commands(
    parser: argparse.ArgumentParser, path: tuple[str, ...] = ()
) -> list[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    """Every command and subcommand under `parser`, as (its words, its parser)."""
    found = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found.append(((*path, name), sub))
                found += _commands(sub, (*path, name))
    return found


def test_every_command_has_verbose_and_quiet_in_its_help(capsys: pytest.CaptureFixture[str]) -> None:
    commands = _commands(build_parser())
    words = {" ".join(path) for path, _ in commands}
    assert {"run", "eval dagger", "train all", "log export", "replay play", "sim run", "sim record"} <= words
    for path, _ in commands:
        with pytest.raises(SystemExit) as exit_info:
            main([*path, "--help"])
        out = capsys.readouterr().out
        assert exit_info.value.code == 0, path
        assert "-v, --verbose" in out and "-q, --quiet" in out, f"lvd {' '.join(path)} --help:\n{out}"


SOME = [("run",), ("eval", "dagger", "-o", "d"), ("train", "all", "-o", "w"), ("log", "export", "x.mcap"),
        ("replay", "play", "x.mcap"), ("sim", "run", "--route", "straight")]  # fmt: skip


@pytest.mark.parametrize("words", SOME)
def test_verbose_and_quiet_before_or_after_the_command(words: tuple[str, ...]) -> None:
    for flag, dest in (("-v", "verbose"), ("--verbose", "verbose"), ("-q", "quiet"), ("--quiet", "quiet")):
        for argv in ((flag, *words), (*words, flag), (words[0], flag, *words[1:])):
            args = _parse(*argv)
            other = "quiet" if dest == "verbose" else "verbose"
            assert getattr(args, dest) is True and getattr(args, other) is False, argv
    plain = _parse(*words)  # a subcommand's unset flag leaves the top-level default alone
    assert (plain.verbose, plain.quiet) == (False, False)


def _error(*words: str) -> tuple[int, list[str]]:
    proc = subprocess.run([*LVD, *words], capture_output=True, text=True, timeout=60, check=False)
    return proc.returncode, [line for line in proc.stderr.splitlines() if "error:" in line]


@pytest.mark.parametrize(
    "words",
    [
        ("nosuch",),
        ("run", "--bogus"),
        ("train", "all", "--episodes", "many"),
        ("log", "export"),  # the file missing
        ("-v", "run", "-q"),
        ("eval", "dagger", "-o", "d", "-v", "-q"),
        ("run", "--check-config", "--format", "yaml"),
    ],
)
def test_a_bad_invocation_exits_non_zero_with_one_error_line(words: tuple[str, ...]) -> None:
    rc, errors = _error(*words)
    assert rc == 2 and len(errors) == 1 and errors[0].startswith("lvd"), (words, rc, errors)
