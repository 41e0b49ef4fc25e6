"""Regenerate the example log, `examples/demo-lvd-nmpc/part-0000.mcap`: a few seconds of `lvd demo`
with LVD-NMPC (the shipped weights) on the `straight` route of one evaluation seed, with every CAN
frame (`log.raw_can=true`), the scene (route, road edges, candidates, plan, footprint, true
obstacles) and the camera at JPEG quality 30 (the simulated camera's own encoding, so the network
saw the frames the log holds; 85 by default), well under 3 MB.

    make example-log          # or: .venv/bin/python examples/make_example_log.py [--seconds S]

The drive is reproducible in content (route, seed, policy, duration, settings fixed; the MPC has
no deadline, so no fallback depends on the machine's timing), not byte for byte: the demo runs in
real time over loopback Zenoh, so stamps are wall-clock and a loaded machine moves the odd frame.
"""

from __future__ import annotations

import argparse
import asyncio
import shutil
import sys
import tempfile
from pathlib import Path

from bridge.sim.demo import run_demo

EXAMPLE = Path(__file__).resolve().parent / "demo-lvd-nmpc"
ROUTE = "straight"
SEED = 1_000_002  # the demo's: an evaluation seed, obstacles the networks never saw
POLICY = "lvd-nmpc"
SECONDS = 5.0  # s of simulated driving after the daemon started
JPEG_QUALITY = 30  # ~9 kB a 640x360 frame instead of ~44 kB at 85
OVERRIDES = ("mpc.deadline_s=null", "log.raw_can=true", "log.camera=true")
MAX_BYTES = 3 << 20


async def make_example(out: Path = EXAMPLE, seconds: float = SECONDS) -> list[Path]:
    """Drive the demo and replace `out`'s log parts with its log's; the parts written."""
    with tempfile.TemporaryDirectory(prefix="lvd-example-") as tmp:
        result = await run_demo(
            route=ROUTE,
            policy=POLICY,
            seed=SEED,
            duration=seconds,
            out=Path(tmp),
            overrides=OVERRIDES,
            jpeg_quality=JPEG_QUALITY,
        )
        if result.log_dir is None:
            raise RuntimeError("the demo wrote no log")
        parts = sorted(result.log_dir.glob("part-*.mcap"))
        out.mkdir(parents=True, exist_ok=True)
        for old in out.glob("part-*.mcap"):
            old.unlink()
        for part in parts:
            shutil.copy2(part, out / part.name)
    return sorted(out.glob("part-*.mcap"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=SECONDS, help=f"s of driving (default {SECONDS})")
    parser.add_argument("--out", type=Path, default=EXAMPLE, help="the run directory to write (default: %(default)s)")
    args = parser.parse_args(argv)
    parts = asyncio.run(make_example(args.out, args.seconds))
    size = sum(p.stat().st_size for p in parts)
    for part in parts:
        print(f"{part}  {part.stat().st_size} bytes")
    if size > MAX_BYTES:
        print(f"make_example_log: {size} bytes, more than {MAX_BYTES}: shorten --seconds", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
