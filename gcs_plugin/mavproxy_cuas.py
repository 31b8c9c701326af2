"""MAVProxy module: acoustic C-UAS targets as ADSB_VEHICLE on every MAVProxy output.

Load it in MAVProxy (the package must be importable by MAVProxy's Python, e.g.
MAVProxy installed in the same virtualenv as cuas):

    module load gcs_plugin.mavproxy_cuas

MAVProxy tries `MAVProxy.modules.mavproxy_<NAME>` and then `<NAME>` itself,
so the dotted name imports this file. Non-interactive:

    mavproxy.py --master=udpin:127.0.0.1:14550 --out=udpout:127.0.0.1:14551 --nowait \
        --non-interactive --cmd="module load gcs_plugin.mavproxy_cuas; cuas play tracks.jsonl"

Commands (module name `cuas`):

    cuas play FILE      play a track stream (gcs_plugin.track_stream JSON lines) in real time
    cuas stop           stop playing
    cuas status         what is playing and how many ADSB_VEHICLE were sent

The cues (ADSB_VEHICLE, HEARTBEAT; FOLLOW_TARGET etc. when configured) are
made by the same `MavlinkCueSink` as `cuas run`, with a transport that writes
each packet to all of MAVProxy's outputs, so every GCS behind MAVProxy sees the
targets. Messages from the master are fed to the sink (vehicle system id, gimbal
manager replies). use_vehicle_sysid is on: once the vehicle's heartbeat has been
seen the targets carry its system id, which QGroundControl needs. Nothing
blocks: idle_task plays what is due and returns.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from MAVProxy.modules.lib import mp_module

from gcs_plugin.mavlink_config import MavlinkConfig
from gcs_plugin.mavlink_link import Transport
from gcs_plugin.mavlink_out import MavlinkCueSink
from gcs_plugin.track_stream import TrackStream, read_track_stream

__all__ = ["CuasModule", "MavproxyOutputs", "init"]


class MavproxyOutputs(Transport):
    """Writes to every MAVProxy output; reads what the module was handed from the master."""

    def __init__(self, mpstate: Any) -> None:
        self._mpstate = mpstate
        self._rx = bytearray()

    def feed(self, packet: bytes) -> None:
        """Queue bytes of a master message for the sink's parser."""
        self._rx.extend(packet)

    def write(self, packet: bytes) -> None:
        for out in list(getattr(self._mpstate, "mav_outputs", [])):
            try:
                out.write(packet)
            except OSError:
                continue

    def read(self) -> bytes:
        data = bytes(self._rx)
        self._rx.clear()
        return data


class CuasModule(mp_module.MPModule):
    """The `cuas` MAVProxy module (see the module docstring)."""

    def __init__(self, mpstate: Any, clock: Callable[[], float] = time.time) -> None:
        super().__init__(mpstate, "cuas", "acoustic counter-UAS cueing")
        self._clock = clock
        self._transport = MavproxyOutputs(mpstate)
        self._sink: MavlinkCueSink | None = None
        self._stream: TrackStream | None = None
        self._next = 0
        self._start_wall = 0.0
        self._t_first = 0.0
        self.add_command("cuas", self.cmd_cuas, "acoustic C-UAS cueing",
                         ["play (FILENAME)", "stop", "status"])

    def cmd_cuas(self, args: list[str]) -> None:
        usage = "usage: cuas play FILE | stop | status"
        if not args:
            print(usage)
        elif args[0] == "play" and len(args) == 2:
            try:
                self._play(args[1])
            except (OSError, ValueError) as exc:
                print(f"cuas: {exc}")
        elif args[0] == "stop":
            self._stop()
        elif args[0] == "status":
            n = len(self._stream.items) if self._stream else 0
            sent = self._sink.adsb_sent if self._sink else 0
            print(f"cuas: playing {self._next}/{n} track updates, {sent} ADSB_VEHICLE sent")
        else:
            print(usage)

    def _play(self, path: str) -> None:
        self._stop()
        stream = read_track_stream(path)
        cfg = MavlinkConfig(use_vehicle_sysid=True, simulated=stream.simulated)
        self._sink = MavlinkCueSink(cfg, stream.site, transport=self._transport)
        self._stream = stream
        self._next = 0
        self._start_wall = self._clock()
        self._t_first = stream.items[0][1].t if stream.items else 0.0
        print(f"cuas: playing {len(stream.items)} track updates from {path}")

    def _stop(self) -> None:
        if self._sink is not None:
            self._sink.close()
        self._sink = None
        self._stream = None

    def mavlink_packet(self, m: Any) -> None:
        if self._sink is not None and m.get_type() != "BAD_DATA":
            self._transport.feed(bytes(m.get_msgbuf()))

    def idle_task(self) -> None:
        if self._sink is None or self._stream is None:
            return
        now_s = self._t_first + (self._clock() - self._start_wall)
        items = self._stream.items
        while self._next < len(items) and items[self._next][1].t <= now_s:
            array_id, track = items[self._next]
            self._sink.on_track(array_id, track, now_s)
            self._next += 1
        self._sink.tick(now_s)

    def unload(self) -> None:
        self._stop()
        super().unload()


def init(mpstate: Any) -> CuasModule:
    """MAVProxy's module entry point."""
    return CuasModule(mpstate)
