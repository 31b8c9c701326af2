"""Every zenoh key expression of the system: the one place that spells `cuas/...`.

`<site>` and `<array>` are single key chunks (`check_key_name`); `*` in an argument makes the
key a wildcard expression for a subscriber or a liveliness query.

    cuas/<site>/array/<array>/audio            chunks (adapters.wire payloads)
    cuas/<site>/array/<array>/info             queryable: geometry, fs, sample format, simulated
    cuas/<site>/array/<array>/alive/<source>   a mic node's liveliness token while it runs
    cuas/<site>/array/<array>/measurements     one array's localizer measurements (site fusion)
    cuas/<site>/array/<array>/status           one array's status (site fusion)
    cuas/<site>/tracks/<track>                 the plugin's tracks (gcs_plugin.cues.track_publisher)
    cuas/<site>/plugin/worker/<array>          a `cuas run` worker's token once it subscribes
    cuas/<site>/cue/select                     the operator's choice of the track the cameras
                                               follow (gcs_plugin.cues.cue_select)

Ownership of these keys under access control is adapters.zenoh_config.ZenohAccess.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import zenoh

ROOT = "cuas"
"""The first chunk of every key."""


def check_key_name(kind: str, name: str) -> str:
    """A site or array name must be one non-empty key-expression chunk (no / * $ ? #)."""
    if not isinstance(name, str) or not name or any(c in name for c in "/*$?# "):
        raise ValueError(f"{kind} name {name!r}: expected a non-empty name without / * $ ? # "
                         "or spaces")
    return name


def site_key(site: str) -> str:
    """`cuas/<site>`: the prefix of every key of one site."""
    return f"{ROOT}/{site}"


def arrays_prefix(site: str) -> str:
    """`cuas/<site>/array/`: the prefix of every array's keys (ends with `/`)."""
    return f"{site_key(site)}/array/"


def array_key(site: str, array_id: str) -> str:
    """`cuas/<site>/array/<array>`: the prefix of one array's keys."""
    return f"{arrays_prefix(site)}{array_id}"


def audio_key(site: str, array_id: str) -> str:
    """`cuas/<site>/array/<array>/audio`."""
    return f"{array_key(site, array_id)}/audio"


def info_key(site: str, array_id: str) -> str:
    """`cuas/<site>/array/<array>/info`."""
    return f"{array_key(site, array_id)}/info"


def alive_key(site: str, array_id: str) -> str:
    """`cuas/<site>/array/<array>/alive` (a node's token adds `/<source>`: `alive_token_key`)."""
    return f"{array_key(site, array_id)}/alive"


def alive_token_key(site: str, array_id: str, source: str) -> str:
    """`cuas/<site>/array/<array>/alive/<source>`: the token of the publisher `source`."""
    return f"{alive_key(site, array_id)}/{source}"


def source_name(source_id: zenoh.EntityGlobalId) -> str:
    """A publisher's source id as one key chunk: `<zid>-<eid>` (hex zid, decimal eid)."""
    return f"{source_id.zid}-{source_id.eid}"


def measurements_key(site: str, array_id: str) -> str:
    """`cuas/<site>/array/<array>/measurements`: one array's measurements for site fusion."""
    return f"{array_key(site, array_id)}/measurements"


def status_key(site: str, array_id: str) -> str:
    """`cuas/<site>/array/<array>/status`: one array's status for site fusion."""
    return f"{array_key(site, array_id)}/status"


def tracks_key(site: str, track: str) -> str:
    """`cuas/<site>/tracks/<track>` (`**` for every track)."""
    return f"{site_key(site)}/tracks/{track}"


def plugin_key(site: str, rest: str) -> str:
    """`cuas/<site>/plugin/<rest>`: the plugin's own keys (`**` for all of them)."""
    return f"{site_key(site)}/plugin/{rest}"


def worker_key(site: str, array_id: str) -> str:
    """`cuas/<site>/plugin/worker/<array>`: the token of the `cuas run` worker that runs the
    array (its first array); `*` for every worker."""
    return plugin_key(site, f"worker/{array_id}")


def cue_select_key(site: str) -> str:
    """`cuas/<site>/cue/select`: the operator's choice of the track the cameras follow."""
    return f"{site_key(site)}/cue/select"
