#!/usr/bin/env python3
"""Check the junit xml of a vcan run (tests/vm/run_vcan.sh): fail unless vcan tests really ran.

Usage: check_junit.py [PATH]   (default: .cache/vm/vcan-junit.xml under the repository)

Prints one line, e.g. ``vcan: 5 passed, 0 failed, 0 skipped``, and exits
  0  at least one test passed and none failed or errored
  1  a test failed or errored, or none passed (skipped tests do not count as passed)
  2  the file is missing or is not junit xml
Standard library only.
"""

from __future__ import annotations

import sys
import xml.etree.ElementTree as ET
from pathlib import Path

DEFAULT = Path(__file__).resolve().parents[2] / ".cache" / "vm" / "vcan-junit.xml"


def count(root: ET.Element) -> dict[str, int]:
    """Tallies the <testcase> outcomes under a <testsuites> or <testsuite> root."""
    counts = {"passed": 0, "failed": 0, "errors": 0, "skipped": 0}
    for case in root.iter("testcase"):
        tags = {child.tag for child in case}
        if "failure" in tags:
            counts["failed"] += 1
        elif "error" in tags:
            # pytest reports an error in setup/teardown as a second <error> on a
            # passed or failed case; both count against the run.
            counts["errors"] += 1
        elif "skipped" in tags:
            counts["skipped"] += 1
        else:
            counts["passed"] += 1
    # Collection errors come as suite-level counts without a <testcase>.
    suite_errors = sum(int(s.get("errors", "0") or 0) for s in root.iter("testsuite"))
    counts["errors"] = max(counts["errors"], suite_errors)
    return counts


def main(argv: list[str]) -> int:
    if len(argv) > 2 or (len(argv) == 2 and argv[1] in {"-h", "--help"}):
        print(__doc__.strip(), file=sys.stderr)
        return 2
    path = Path(argv[1]) if len(argv) == 2 else DEFAULT
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        print(f"vcan: cannot read junit xml {path}: {exc}")
        return 2
    if root.tag not in {"testsuites", "testsuite"}:
        print(f"vcan: {path} is not junit xml (root <{root.tag}>)")
        return 2
    c = count(root)
    summary = f"vcan: {c['passed']} passed, {c['failed']} failed, {c['skipped']} skipped"
    if c["errors"]:
        summary += f", {c['errors']} errors"
    if c["failed"] or c["errors"]:
        print(f"{summary} -- FAILED")
        return 1
    if c["passed"] == 0:
        print(f"{summary} -- FAILED: no vcan test passed")
        return 1
    print(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
