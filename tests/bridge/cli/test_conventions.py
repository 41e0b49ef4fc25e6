"""What every `lvd` command does the same way: a reader that goes away ends it quietly, and the
shell completes its commands and options (argcomplete), run as the installed `lvd` is."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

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
