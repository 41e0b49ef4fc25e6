"""`lvd log export LOG --format asc|blf`: the CAN frames of a log (`/can/tx`, `/can/rx`), from a
part file or a whole run directory, in a CAN tool's format, written by python-can's own writers
(`can.Logger`: Vector ASC and BLF, the formats CANalyzer, CANoe and asammdf read).

    report = export_can("logs/<run>", "drive.asc")     # -> CanExportReport(output, frames)

`python -m can.logconvert part-0000.mcap drive.asc` does the same for one part file (python-can
finds our reader through its `can.io.message_reader` entry point, `replay.log.can_io`); python-can
picks a reader by the file's suffix, so a run directory goes through this command instead.
A log without frames (written with `log.raw_can=false`) gives an empty file and `frames == 0`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import can

from replay.log.can_io import McapCanReader

CAN_FORMATS: Final = ("asc", "blf")


@dataclass(frozen=True)
class CanExportReport:
    output: Path
    frames: int
    damage: tuple[str, ...]  # what of a truncated or damaged log could not be read


def export_can(source: str | os.PathLike[str], output: str | os.PathLike[str]) -> CanExportReport:
    """Write the CAN frames of `source` (a log file or run directory) to `output`, whose suffix
    (`.asc`, `.blf`) picks python-can's writer. LogFormatError / OSError for a source that is not
    a log (a directory without part files among them), ValueError for an unknown suffix."""
    out = Path(output)
    suffix = out.suffix.lower().lstrip(".")
    if suffix not in CAN_FORMATS:
        raise ValueError(f"{out}: choose a .{' or .'.join(CAN_FORMATS)} file for the CAN frames")
    reader = McapCanReader(Path(source))  # opens the parts first: no output for a source that is not a log
    with can.Logger(str(out)) as writer:
        for frame in reader:
            writer.on_message_received(frame)
    return CanExportReport(out, reader.frames, tuple(reader.reader.damage_report()))


__all__ = ["CAN_FORMATS", "CanExportReport", "export_can"]
