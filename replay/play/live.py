"""`lvd replay play --foxglove`: every channel of the log being played, served on a live view at the
player's pace (the player itself publishes only the inputs on Zenoh).

`LiveMirror` reads the log's raw records in a thread of its own and hands each to the `LiveView`
once the player has published its inputs up to that record's log time (`Player.position_ns`), so
the camera, the scene, the plans and the CAN channels appear in Foxglove as they did in the drive,
paused with the player and shifted with its loop passes. The payloads go out as logged: Foxglove
sees what it sees when it opens the file.
"""

from __future__ import annotations

import logging
import threading
from typing import Final

from bridge.record.live_view import LiveView
from bridge.record.log_format import ChannelSpec
from replay.log.reader import read_log
from replay.log.records import RawMessage
from replay.play.player import Player

log = logging.getLogger(__name__)

POLL_S: Final = 0.005  # s between looks at the player's position (its inputs come at 100 Hz)


def _spec(raw: RawMessage) -> ChannelSpec:
    schema = raw.schema
    return ChannelSpec(
        raw.channel.topic,
        raw.channel.message_encoding,
        schema.name if schema is not None else "",
        schema.encoding if schema is not None else "",
        bytes(schema.data) if schema is not None else b"",
    )


class LiveMirror:
    """Serves a played log's records on `view` as the player reaches them (see the module docstring)."""

    def __init__(self, player: Player, view: LiveView) -> None:
        self.player = player
        self.view = view
        self.served = 0  # records handed to the view
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="replay:live-view", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self, drain_s: float = 0.0) -> None:
        """Stop, after up to `drain_s` s for what is left of the pass to go out."""
        if self._thread.is_alive():
            self._thread.join(drain_s)
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)

    def _run(self) -> None:
        try:
            passes = 0
            while not self._stop.is_set():
                self._pass(passes)
                if not self.player.options.loop:
                    return
                passes += 1
                while self.player.progress.passes < passes and not self._stop.is_set():
                    self._stop.wait(POLL_S)
        except Exception:  # the view is a window on the replay: it must not stop it
            log.exception("live view of the replay failed; playback goes on without it")

    def _pass(self, index: int) -> None:
        player = self.player
        shift_ns = round(index * (player.progress.duration_s + 1.0) * 1e9)  # the player's loop shift (LOOP_GAP_S)
        specs: dict[int, ChannelSpec] = {}
        for _, raw in read_log(player.path).raw_messages(log_time_order=True):
            log_time = raw.message.log_time
            if not player.segment_start_ns <= log_time <= player.segment_end_ns:
                continue
            if not self._ready(index, log_time):
                self.view.flush()  # what the player has reached goes out before the wait
                while not self._ready(index, log_time):
                    if self._stop.wait(POLL_S):
                        return
            spec = specs.get(raw.channel.id)
            if spec is None:
                spec = specs[raw.channel.id] = _spec(raw)
            self.view.write(spec, log_time + shift_ns, bytes(raw.message.data))
            self.served += 1
        self.view.flush()

    def _ready(self, index: int, log_time: int) -> bool:
        """The player has published its inputs up to `log_time` in pass `index` (or is past that pass)."""
        player = self.player
        if player.progress.passes > index:
            return True
        position = player.position_ns
        return position is not None and player.pass_index == index and position >= log_time
