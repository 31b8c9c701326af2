"""The [mavlink] and [[cameras]] parts of site.toml as validated frozen dataclasses.

`gcs_plugin.app.config` composes these into the whole site configuration; this
module only knows its own tables. Every parse error is a ValueError that
names the key (`where.key`) and the value that was expected.

Defaults and why:
- source_system 200, source_component 191 (MAV_COMP_ID_ONBOARD_COMPUTER):
  a dedicated system id that is neither a vehicle's usual 1 nor a GCS's 255,
  and the component id companion computers use. With use_vehicle_sysid the
  cues take the system id of the first vehicle heard (QGroundControl shows
  ADSB_VEHICLE only from a vehicle it knows).
- icao_base 0xF0C000, icao_count 256: ICAO 24-bit addresses F00000-FFFFFF are
  not allocated to any state (ICAO Annex 10 vol III), so these cannot be a real
  aircraft's address. Each confirmed track gets the next address of the range.
- callsign_prefix "CUAS": callsign = prefix + a 4-digit track number (8 chars,
  what ADSB_VEHICLE.callsign holds).
- cameras: target_system 1, target_component 1. The gimbal manager of Gimbal
  Protocol v2 runs inside the autopilot on both PX4 (its `gimbal` module, which
  answers as the autopilot's component, MAV_COMP_ID_AUTOPILOT1 = 1) and
  ArduPilot (AP_Mount, also component 1); a separate manager (a companion or a
  smart gimbal that implements the manager itself, often MAV_COMP_ID_GIMBAL =
  154) is configured with its own target_component. take_control "when-free":
  an operator (or another controller) that holds primary control keeps it.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "CameraConfig",
    "InterceptorConfig",
    "MavlinkConfig",
    "parse_cameras",
    "parse_mavlink_config",
]

CAMERA_MODES = ("pitchyaw", "roi")
"""`mode` of a camera: GIMBAL_MANAGER_SET_PITCHYAW to its manager, or DO_SET_ROI_LOCATION."""
TAKE_CONTROL = ("when-free", "always")
"""`take_control` of a camera: ask for primary control only while nobody else holds it, or
always (take it back from an operator)."""

_URL_RE = re.compile(r"^(udpout|udpin|udp|udpbcast|tcp|tcpin):[^:]+:\d{1,5}$")
_CALLSIGN_RE = re.compile(r"^[A-Z0-9]{1,4}$")
_PEER_RE = re.compile(r"^[A-Za-z0-9.\-]{1,253}(:\d{1,5})?$")


@dataclass(frozen=True)
class InterceptorConfig:
    """Interceptor cue options.

    Attributes:
        follow_target: send FOLLOW_TARGET (#144) per confirmed track.
        virtual_systems: also act as one virtual MAVLink system per target that sends
            HEARTBEAT and GLOBAL_POSITION_INT (for ArduPilot Follow with FOLL_SYSID, or
            MAV_CMD_DO_SET_ROI_SYSID).
        virtual_sysid_base: system id of the first virtual target.
        virtual_sysid_count: how many ids the range holds (ids are reused round-robin).
        rate_hz: rate of FOLLOW_TARGET / GLOBAL_POSITION_INT per target.
    """

    follow_target: bool = False
    virtual_systems: bool = False
    virtual_sysid_base: int = 210
    virtual_sysid_count: int = 10
    rate_hz: float = 4.0


@dataclass(frozen=True)
class MavlinkConfig:
    """MAVLink output.

    Attributes:
        url: pymavlink connection string: udpout:HOST:PORT (send to a GCS), udpin:HOST:PORT
            (listen; reply to whoever spoke last), tcp:HOST:PORT, tcpin:HOST:PORT, or a serial
            device path (/dev/ttyUSB0, COM3) with `baud`.
        baud: serial baud rate (ignored for network URLs).
        source_system: our MAVLink system id (1..255).
        source_component: our component id (1..255); 191 = MAV_COMP_ID_ONBOARD_COMPUTER.
        use_vehicle_sysid: take the system id of the first vehicle heard from the configured
            peer: the udpout target, the other end of a tcp/serial link, or `vehicle_address`
            (udpin/udp/tcpin have no peer without it, so nothing is latched there).
        vehicle_sysid: the vehicle's system id, given (1..255): the cues use it from the
            start and nothing heard changes it (None: use_vehicle_sysid decides).
        vehicle_address: "HOST" or "HOST:PORT" of the vehicle (or its router) on a
            udpin/udp/tcpin link: only its heartbeats may set the system id.
        adsb_rate_hz: ADSB_VEHICLE rate per confirmed track, Hz.
        heartbeat_hz: HEARTBEAT rate, Hz.
        signing_key_file: path of a 32-byte MAVLink 2 signing key, or None for no signing.
        require_signed: drop incoming messages that are not correctly signed (needs a key);
            None (the default) means true when signing_key_file is set. With false, unsigned
            messages are accepted but a wrong signature is still dropped (and counted).
        signing_link_id: link id written into signatures (0..255).
        icao_base: first ICAO address of the range handed to tracks (24-bit).
        icao_count: size of that range.
        callsign_prefix: 1-4 upper-case letters/digits.
        simulated: the input is simulated (sets ADSB_FLAGS_SIMULATED).
        interceptor: interceptor cue options.
    """

    url: str = "udpout:127.0.0.1:14550"
    baud: int = 57600
    source_system: int = 200
    source_component: int = 191
    use_vehicle_sysid: bool = False
    vehicle_sysid: int | None = None
    vehicle_address: str | None = None
    adsb_rate_hz: float = 4.0
    heartbeat_hz: float = 1.0
    signing_key_file: Path | None = None
    require_signed: bool | None = None
    signing_link_id: int = 0
    icao_base: int = 0xF0C000
    icao_count: int = 256
    callsign_prefix: str = "CUAS"
    simulated: bool = False
    interceptor: InterceptorConfig = InterceptorConfig()

    def __post_init__(self) -> None:
        _check_url(self.url, "url")
        _check_int(self.source_system, "source_system", 1, 255)
        _check_int(self.source_component, "source_component", 1, 255)
        _check_int(self.baud, "baud", 1, 10_000_000)
        _check_rate(self.adsb_rate_hz, "adsb_rate_hz")
        _check_rate(self.heartbeat_hz, "heartbeat_hz")
        _check_int(self.signing_link_id, "signing_link_id", 0, 255)
        _check_int(self.icao_base, "icao_base", 0, 0xFFFFFF)
        _check_int(self.icao_count, "icao_count", 1, 0x1000000)
        if self.icao_base + self.icao_count > 0x1000000:
            raise ValueError(f"icao_base + icao_count must be <= 0x1000000 (24-bit addresses), "
                             f"got 0x{self.icao_base:06X} + {self.icao_count}")
        if not _CALLSIGN_RE.match(self.callsign_prefix):
            raise ValueError(f"callsign_prefix must be 1-4 characters A-Z/0-9, got "
                             f"{self.callsign_prefix!r}")
        if self.require_signed and self.signing_key_file is None:
            raise ValueError("require_signed = true needs signing_key_file")
        if self.require_signed is None:  # the default: signatures required with a key
            object.__setattr__(self, "require_signed", self.signing_key_file is not None)
        if self.vehicle_sysid is not None:
            _check_int(self.vehicle_sysid, "vehicle_sysid", 1, 255)
        if self.vehicle_address is not None and not _PEER_RE.match(self.vehicle_address):
            raise ValueError(f"vehicle_address must be HOST or HOST:PORT, got "
                             f"{self.vehicle_address!r}")
        ic = self.interceptor
        _check_int(ic.virtual_sysid_base, "interceptor.virtual_sysid_base", 1, 255)
        _check_int(ic.virtual_sysid_count, "interceptor.virtual_sysid_count", 1, 255)
        if ic.virtual_sysid_base + ic.virtual_sysid_count - 1 > 255:
            raise ValueError("interceptor.virtual_sysid_base + virtual_sysid_count - 1 must be "
                             f"<= 255, got {ic.virtual_sysid_base} + {ic.virtual_sysid_count}")
        _check_rate(ic.rate_hz, "interceptor.rate_hz")


@dataclass(frozen=True)
class CameraConfig:
    """A pan-tilt camera behind a MAVLink gimbal manager (Gimbal Protocol v2).

    Attributes:
        name: label.
        lat, lon: WGS84 degrees of the gimbal's rotation centre.
        alt_amsl: its altitude, metres AMSL.
        mount_yaw_deg: compass bearing of the mount's forward axis (yaw 0), deg from true north.
        target_system, target_component: ids of its gimbal manager (default 1, 1: the
            autopilot of system 1, where PX4 and ArduPilot run the manager); in "roi" mode
            the vehicle that receives the ROI.
        gimbal_device_id: which gimbal of that manager (0 = all).
        rate_hz: command rate (pitch/yaw or ROI), Hz.
        latency_s: known delay from our command to the camera looking (lead time), s: the
            aim is the track predicted to the command's send time + latency_s (UTC).
        mode: "pitchyaw" (GIMBAL_MANAGER_SET_PITCHYAW after taking control with
            DO_GIMBAL_MANAGER_CONFIGURE) or "roi" (MAV_CMD_DO_SET_ROI_LOCATION as
            COMMAND_INT to the vehicle, which points its own gimbal; lat/lon/alt_amsl are
            then unused for pointing but still name the camera's place for the config).
        take_control: "when-free" (default: never take primary control from another
            controller that GIMBAL_MANAGER_STATUS names; count a refusal instead) or
            "always" (ask for control even then).
    """

    name: str
    lat: float
    lon: float
    alt_amsl: float
    mount_yaw_deg: float = 0.0
    target_system: int = 1
    target_component: int = 1
    gimbal_device_id: int = 0
    rate_hz: float = 5.0
    latency_s: float = 0.0
    mode: str = "pitchyaw"
    take_control: str = "when-free"

    def __post_init__(self) -> None:
        where = f"camera {self.name!r}"
        if self.mode not in CAMERA_MODES:
            raise ValueError(f"{where}: mode must be one of {', '.join(CAMERA_MODES)}, "
                             f"got {self.mode!r}")
        if self.take_control not in TAKE_CONTROL:
            raise ValueError(f"{where}: take_control must be one of {', '.join(TAKE_CONTROL)}, "
                             f"got {self.take_control!r}")
        if not (-90.0 <= float(self.lat) <= 90.0):
            raise ValueError(f"{where}: lat must be in [-90, 90] deg, got {self.lat!r}")
        if not (-180.0 <= float(self.lon) <= 180.0):
            raise ValueError(f"{where}: lon must be in [-180, 180] deg, got {self.lon!r}")
        for key in ("alt_amsl", "mount_yaw_deg", "latency_s"):
            if not math.isfinite(float(getattr(self, key))):
                raise ValueError(f"{where}: {key} must be finite, got {getattr(self, key)!r}")
        if self.latency_s < 0:
            raise ValueError(f"{where}: latency_s must be >= 0 s, got {self.latency_s!r}")
        _check_int(self.target_system, f"{where}: target_system", 1, 255)
        _check_int(self.target_component, f"{where}: target_component", 1, 255)
        _check_int(self.gimbal_device_id, f"{where}: gimbal_device_id", 0, 255)
        _check_rate(self.rate_hz, f"{where}: rate_hz")


def _short(v: Any) -> str:
    """repr of a config value, at most 60 characters (a 400-digit number stays one line)."""
    r = repr(v)
    return r if len(r) <= 60 else f"{r[:28]}...{r[-12:]} ({len(r)} characters)"


def _check_int(value: Any, name: str, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {_short(value)}")


def _check_rate(value: Any, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or \
            not (0.0 < value <= 100.0 and math.isfinite(value)):
        raise ValueError(f"{name} must be a rate in (0, 100] Hz, got {_short(value)}")


def _check_url(url: Any, name: str) -> None:
    if not isinstance(url, str) or not url:
        raise ValueError(f"{name} must be a connection string such as "
                         f"'udpout:127.0.0.1:14550', got {_short(url)}")
    if _URL_RE.match(url) or url.startswith("/dev/") or re.match(r"^COM\d+$", url):
        return
    raise ValueError(f"{name} must be udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT, "
                     f"tcpin:HOST:PORT or a serial device (/dev/..., COMn), got {_short(url)}")


_TYPES: dict[str, tuple[type, ...]] = {
    "url": (str,), "baud": (int,), "source_system": (int,), "source_component": (int,),
    "use_vehicle_sysid": (bool,), "vehicle_sysid": (int,), "vehicle_address": (str,),
    "adsb_rate_hz": (int, float), "heartbeat_hz": (int, float),
    "signing_key_file": (str,), "require_signed": (bool,), "signing_link_id": (int,),
    "icao_base": (int,), "icao_count": (int,), "callsign_prefix": (str,), "simulated": (bool,),
}
_INTERCEPTOR_TYPES: dict[str, tuple[type, ...]] = {
    "follow_target": (bool,), "virtual_systems": (bool,), "virtual_sysid_base": (int,),
    "virtual_sysid_count": (int,), "rate_hz": (int, float),
}
_CAMERA_TYPES: dict[str, tuple[type, ...]] = {
    "name": (str,), "lat": (int, float), "lon": (int, float), "alt_amsl": (int, float),
    "mount_yaw_deg": (int, float), "target_system": (int,), "target_component": (int,),
    "gimbal_device_id": (int,), "rate_hz": (int, float), "latency_s": (int, float),
    "mode": (str,), "take_control": (str,),
}
_CAMERA_REQUIRED = ("name", "lat", "lon", "alt_amsl")


def _typed(table: dict[str, Any], types: dict[str, tuple[type, ...]], where: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key not in types:
            raise ValueError(f"{where}.{key}: unknown key (expected one of {', '.join(types)})")
        want = types[key]
        ok = isinstance(value, want) and not (isinstance(value, bool) and bool not in want)
        if not ok:
            names = " or ".join(t.__name__ for t in want)
            raise ValueError(f"{where}.{key} must be {names}, got {_short(value)}")
        if float in want and not isinstance(value, bool):
            try:
                value = float(value)
            except OverflowError:  # a 400-digit integer
                raise ValueError(f"{where}.{key} = {_short(value)}: too large a number"
                                 ) from None
        elif isinstance(value, int) and not isinstance(value, bool) and abs(value) > 1 << 64:
            raise ValueError(f"{where}.{key} = {_short(value)}: too large an integer")
        out[key] = value
    return out


def _wrap(where: str, fn: Any, **kw: Any) -> Any:
    try:
        return fn(**kw)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from exc


def parse_mavlink_config(table: dict[str, Any], where: str = "[mavlink]") -> MavlinkConfig:
    """Validate a [mavlink] table (with an optional [mavlink.interceptor] sub-table).

    Raises ValueError naming `where.key` and the expected value.
    """
    if not isinstance(table, dict):
        raise ValueError(f"{where} must be a table, got {type(table).__name__}")
    body = dict(table)
    inter_t = body.pop("interceptor", {})
    if not isinstance(inter_t, dict):
        raise ValueError(f"{where}.interceptor must be a table, got {inter_t!r}")
    kw = _typed(body, _TYPES, where)
    if "signing_key_file" in kw:
        kw["signing_key_file"] = Path(kw["signing_key_file"])
    inter = _wrap(f"{where}.interceptor", InterceptorConfig,
                  **_typed(inter_t, _INTERCEPTOR_TYPES, f"{where}.interceptor"))
    return _wrap(where, MavlinkConfig, interceptor=inter, **kw)


def parse_cameras(items: list[Any], where: str = "[[cameras]]") -> tuple[CameraConfig, ...]:
    """Validate the [[cameras]] array of tables; names must be unique.

    Raises ValueError naming `where[i].key` and the expected value.
    """
    if not isinstance(items, list):
        raise ValueError(f"{where} must be an array of tables, got {type(items).__name__}")
    out: list[CameraConfig] = []
    for i, item in enumerate(items):
        w = f"{where}[{i}]"
        if not isinstance(item, dict):
            raise ValueError(f"{w} must be a table, got {item!r}")
        for key in _CAMERA_REQUIRED:
            if key not in item:
                need = ", ".join(_CAMERA_REQUIRED)
                raise ValueError(f"{w}.{key}: missing (a camera needs {need})")
        out.append(_wrap(w, CameraConfig, **_typed(item, _CAMERA_TYPES, w)))
    names = [c.name for c in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"{where}: camera names must be unique, repeated: {dup}")
    return tuple(out)
