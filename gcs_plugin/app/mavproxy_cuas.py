"""MAVProxy module: acoustic C-UAS targets to MAVProxy's outputs, camera cues to its master.

Load it in MAVProxy (the package must be importable by MAVProxy's Python, e.g.
MAVProxy installed in the same virtualenv as cuas):

    module load gcs_plugin.mavproxy_cuas

MAVProxy tries `MAVProxy.modules.mavproxy_<NAME>` and then `<NAME>` itself,
so the dotted name imports this file. Non-interactive:

    mavproxy.py --master=udpin:127.0.0.1:14550 --out=udpout:127.0.0.1:14551 --nowait \
        --non-interactive --cmd="module load gcs_plugin.mavproxy_cuas; cuas live site.toml"

Commands (module name `cuas`):

    cuas live CONFIG    run the live plugin (as `cuas run --config CONFIG`) inside MAVProxy
    cuas play FILE [CONFIG]
                        play a track stream (gcs_plugin.cues.track_stream JSON lines) in real time;
                        with CONFIG, its [mavlink] table and [[cameras]] are used (the
                        cameras are cued as in `cuas live`)
    cuas stop           stop the live plugin or the playback
    cuas status         what runs, how many ADSB_VEHICLE were sent (live: the counters) and
                        how many packets went to the vehicle and to the outputs
    cuas set adsb_to_vehicle 1
                        also send ADSB_VEHICLE to the master (the vehicle's own avoidance);
                        read when `cuas live` / `cuas play` starts (default 0)

`cuas live` reuses gcs_plugin.app.live: a `LiveRunner` (zenoh session, one
`ZenohSource` worker thread per array, one `Pipeline` per array) is built and
started on a background thread, so opening zenoh and warming the pipelines up
never stalls MAVProxy. The runner's worker threads hand every step's track to a
`QueuedCueSink`; `idle_task`, on MAVProxy's own thread, drains that queue into
the real sinks (`gcs_plugin.app.live.build_sinks`: log, MAVLink to MAVProxy's
links, the SBS-1 feed when [sbs] is enabled) and ticks them. So every
MAVLink write happens on MAVProxy's thread (its outputs are not thread-safe)
and idle_task only moves what is queued and returns. `cuas stop`, `module
unload cuas` and MAVProxy's exit stop the runner, join its threads and close
the sinks. The [mavlink] table of the config is used for ids, rates, signing
and the interceptor cue, but its `url` is ignored: the packets go to MAVProxy's
links instead.

Which link each message takes (`gcs_plugin.cues.mavlink.routing.MavproxyRouter`,
the transport of the same `MavlinkCueSink` as `cuas run`):

- to the master (the vehicle, its gimbal manager, its Follow mode): gimbal
  manager commands (COMMAND_LONG MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
  GIMBAL_MANAGER_SET_PITCHYAW), COMMAND_INT (MAV_CMD_DO_SET_ROI_LOCATION),
  FOLLOW_TARGET, and ADSB_VEHICLE only with `cuas set adsb_to_vehicle 1`;
- to every output (each GCS behind MAVProxy): ADSB_VEHICLE (the map);
- to both: HEARTBEAT (ours and the virtual target systems') and the virtual
  systems' GLOBAL_POSITION_INT (a GCS map and a vehicle's FOLL_SYSID read them);
- anything else: the outputs.

Messages from the master are fed to the sink (vehicle system id, gimbal
manager replies: COMMAND_ACK, GIMBAL_MANAGER_STATUS), so the camera handshake
completes on the link its commands went out on. use_vehicle_sysid is on: once
the vehicle's heartbeat has been seen the targets carry its system id, which
QGroundControl needs.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from MAVProxy.modules.lib import mp_module, mp_settings

from adapters.clock import Utc
from gcs_plugin.app.config import SiteConfig, load_config
from gcs_plugin.cues.cue_sink import CueSink, MultiCueSink
from gcs_plugin.cues.mavlink.config import MavlinkConfig
from gcs_plugin.cues.mavlink.link import Transport
from gcs_plugin.cues.mavlink.routing import MavproxyRouter
from gcs_plugin.cues.mavlink.sink import MavlinkCueSink
from gcs_plugin.cues.track_stream import TrackStream, read_track_stream, rebase
from gcs_plugin.types import Track

__all__ = ["CuasModule", "LivePlugin", "QueuedCueSink", "init"]


class QueuedCueSink(CueSink):
    """A CueSink that only queues: the runner's threads put, MAVProxy's thread drains.

    Args:
        maxsize: queued updates kept at most; beyond that an update is dropped and counted.
    """

    def __init__(self, maxsize: int = 10_000) -> None:
        self._q: queue.Queue[tuple[str, Track, Utc]] = queue.Queue(maxsize)
        self.dropped = 0

    def on_track(self, array_id: str, track: Track, now: Utc) -> None:
        try:
            self._q.put_nowait((array_id, track, now))
        except queue.Full:
            self.dropped += 1

    def drain(self, into: CueSink, max_items: int = 500) -> int:
        """Hand at most `max_items` queued updates to `into`; returns how many. Never blocks."""
        n = 0
        while n < max_items:
            try:
                array_id, track, now = self._q.get_nowait()
            except queue.Empty:
                break
            into.on_track(array_id, track, now)
            n += 1
        return n


class LivePlugin:
    """`cuas live CONFIG`: a gcs_plugin.app.live.LiveRunner on a background thread.

    Args:
        config: the site (its [mavlink].url is not used: cues go to `transport`).
        transport: MAVProxy's links (a `MavproxyRouter`: vehicle-bound messages to the
            master, GCS-bound ones to the outputs).
        say: where status lines go (MAVProxy's console).
    """

    def __init__(self, config: SiteConfig, transport: Transport,
                 say: Callable[[str], None] = print) -> None:
        # function-local (start-up time): `module load` and `cuas play` never load zenoh and
        # the loop (gcs_plugin.app.live); `cuas live` does, when it starts the runner
        from gcs_plugin.app.live import build_sinks

        mav = replace(config.mavlink or MavlinkConfig(), use_vehicle_sysid=True)
        self.config = replace(config, mavlink=mav)
        self._say = say
        self.queue = QueuedCueSink()
        sinks = build_sinks(self.config, mavlink_transport=transport)
        self.sink = MultiCueSink(sinks)  # used on MAVProxy's thread only: no lock
        self.mavlink = next(s for s in sinks if isinstance(s, MavlinkCueSink))
        self._stop = threading.Event()
        self.ready = threading.Event()
        self.error: str | None = None
        self.final: dict[str, Any] | None = None
        self._runner: Any = None
        self._thread = threading.Thread(target=self._run, name="cuas-live", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from gcs_plugin.app.live import LiveRunner  # function-local: see __init__

        try:
            runner = LiveRunner(self.config, sink=self.queue)
        except Exception as exc:  # noqa: BLE001 - reported on the console, MAVProxy goes on
            self.error = f"{type(exc).__name__}: {exc}"
            self._say(f"cuas: live plugin failed to start: {self.error}")
            return
        self._runner = runner
        try:
            runner.start()
            self.ready.set()
            self._say(f"cuas: live on site {self.config.site.name}, arrays "
                      f"{', '.join(runner.runners)}, listen {list(runner.zenoh_settings.listen)}")
            self._stop.wait()
        finally:
            self.final = runner.close()

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def counters(self) -> dict[str, Any] | None:
        """The runner's counters (final ones once stopped; None before it started)."""
        if self.final is not None:
            return self.final
        return self._runner.counters() if self.ready.is_set() else None

    def pump(self, now: Utc) -> int:
        """On MAVProxy's thread: queued tracks -> sinks, then tick them. Never blocks."""
        n = self.queue.drain(self.sink)
        self.sink.tick(now)
        return n

    def stop(self, timeout_s: float = 15.0) -> dict[str, Any] | None:
        """Stop the runner (joins its threads), flush what it queued, close the sinks."""
        self._stop.set()
        self._thread.join(timeout_s)
        self.queue.drain(self.sink, max_items=1_000_000)
        self.sink.close()
        return self.final


class CuasModule(mp_module.MPModule):
    """The `cuas` MAVProxy module (see the module docstring)."""

    def __init__(self, mpstate: Any, clock: Callable[[], Utc] = Utc.now) -> None:
        super().__init__(mpstate, "cuas", "acoustic counter-UAS cueing")
        self._clock = clock
        self.cuas_settings = mp_settings.MPSettings([("adsb_to_vehicle", bool, False)])
        self._transport: MavproxyRouter | None = None
        self._sink: MavlinkCueSink | None = None
        self._stream: TrackStream | None = None
        self._live: LivePlugin | None = None
        self._next = 0
        self.add_command("cuas", self.cmd_cuas, "acoustic C-UAS cueing",
                         ["live (FILENAME)", "play (FILENAME) (FILENAME)", "stop", "status",
                          "set"])

    def cmd_cuas(self, args: list[str]) -> None:
        usage = ("usage: cuas live CONFIG | play FILE [CONFIG] | stop | status | "
                 "set [adsb_to_vehicle 0|1]")
        if not args:
            print(usage)
        elif (args[0] == "live" and len(args) == 2) or (args[0] == "play" and len(args) in (2, 3)):
            try:
                if args[0] == "live":
                    self._start_live(args[1])
                else:
                    self._play(args[1], args[2] if len(args) == 3 else None)
            except (OSError, ValueError) as exc:
                print(f"cuas: {exc}")
        elif args[0] == "set":
            self.cuas_settings.command(args[1:])
        elif args[0] == "stop":
            self._stop()
        elif args[0] == "status":
            print(self._status())
        else:
            print(usage)

    def _status(self) -> str:
        if self._live is not None:
            c = self._live.counters()
            sent = self._live.mavlink.adsb_sent
            if c is None:
                return "cuas: live plugin starting" if self._live.running else \
                    f"cuas: live plugin failed: {self._live.error}"
            t = c["totals"]
            return (f"cuas: live, {t.get('received', 0)} chunks, {t.get('steps', 0)} steps, "
                    f"{t.get('confirmed_steps', 0)} confirmed, {sent} ADSB_VEHICLE sent, "
                    f"{self._live.queue.dropped} track updates dropped (queue full)"
                    f"{self._routed()}")
        n = len(self._stream.items) if self._stream else 0
        sent = self._sink.adsb_sent if self._sink else 0
        return (f"cuas: playing {self._next}/{n} track updates, {sent} ADSB_VEHICLE sent"
                f"{self._routed()}")

    def _routed(self) -> str:
        tr = self._transport
        return "" if tr is None else \
            f", {tr.to_master} packets to the vehicle, {tr.to_outputs} to the outputs"

    def _new_router(self) -> MavproxyRouter:
        """A router with the current settings (read when `cuas live` / `cuas play` starts)."""
        self._transport = MavproxyRouter.of_mpstate(
            self.mpstate, adsb_to_vehicle=bool(self.cuas_settings.adsb_to_vehicle))
        return self._transport

    def _start_live(self, path: str) -> None:
        self._stop()
        cfg = load_config(Path(path))
        self._live = LivePlugin(cfg, self._new_router())
        print(f"cuas: starting the live plugin from {path}")

    def _play(self, path: str, config_path: str | None = None) -> None:
        self._stop()
        stream = read_track_stream(path)
        site_cfg = load_config(Path(config_path)) if config_path is not None else None
        mav = (site_cfg.mavlink if site_cfg is not None else None) or MavlinkConfig()
        cfg = replace(mav, use_vehicle_sysid=True, simulated=stream.simulated or mav.simulated)
        cameras = site_cfg.cameras if site_cfg is not None else ()
        self._sink = MavlinkCueSink(cfg, stream.site, cameras=cameras,
                                    transport=self._new_router())
        self._stream = rebase(stream, self._clock())  # played live: on our clock from now
        self._next = 0
        print(f"cuas: playing {len(stream.items)} track updates from {path}")

    def _stop(self) -> None:
        if self._live is not None:
            live, self._live = self._live, None
            final = live.stop()
            if final is not None:
                t = final["totals"]
                print(f"cuas: live plugin stopped: {t.get('received', 0)} chunks, "
                      f"{t.get('steps', 0)} steps, {t.get('confirmed_steps', 0)} confirmed")
        if self._sink is not None:
            self._sink.close()
        self._sink = None
        self._stream = None

    def mavlink_packet(self, m: Any) -> None:
        if self._transport is not None and (self._sink is not None or self._live is not None) \
                and m.get_type() != "BAD_DATA":
            self._transport.feed(bytes(m.get_msgbuf()))

    def idle_task(self) -> None:
        if self._live is not None:
            self._live.pump(self._clock())
            return
        if self._sink is None or self._stream is None:
            return
        now = self._clock()
        items = self._stream.items
        while self._next < len(items) and items[self._next][1].require_utc() <= now:
            array_id, track = items[self._next]
            self._sink.on_track(array_id, track, now)
            self._next += 1
        self._sink.tick(now)

    def unload(self) -> None:
        self._stop()
        super().unload()


def init(mpstate: Any) -> CuasModule:
    """MAVProxy's module entry point."""
    return CuasModule(mpstate)
