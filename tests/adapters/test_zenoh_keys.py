"""adapters.zenoh_keys: every key of the wire contract, spelled in one place."""

from __future__ import annotations

import pytest
import zenoh

from adapters.zenoh_keys import (
    alive_key,
    alive_token_key,
    array_key,
    arrays_prefix,
    audio_key,
    check_key_name,
    info_key,
    measurements_key,
    plugin_key,
    status_key,
    tracks_key,
    worker_key,
)


def test_the_keys_of_the_wire_contract() -> None:
    assert arrays_prefix("lab") == "cuas/lab/array/"
    assert array_key("lab", "rig1") == "cuas/lab/array/rig1"
    assert audio_key("lab", "rig1") == "cuas/lab/array/rig1/audio"
    assert info_key("lab", "rig1") == "cuas/lab/array/rig1/info"
    assert alive_key("lab", "rig1") == "cuas/lab/array/rig1/alive"
    assert alive_token_key("lab", "rig1", "ab12-3") == "cuas/lab/array/rig1/alive/ab12-3"
    assert measurements_key("lab", "rig1") == "cuas/lab/array/rig1/measurements"
    assert status_key("lab", "rig1") == "cuas/lab/array/rig1/status"
    assert tracks_key("lab", "rig1-7") == "cuas/lab/tracks/rig1-7"
    assert plugin_key("lab", "**") == "cuas/lab/plugin/**"
    assert worker_key("lab", "rig1") == "cuas/lab/plugin/worker/rig1"


def test_wildcards_are_key_expressions_zenoh_accepts_and_match_the_keys() -> None:
    for wild, key in ((audio_key("lab", "*"), audio_key("lab", "rig2")),
                      (worker_key("lab", "*"), worker_key("lab", "rig1")),
                      (tracks_key("lab", "**"), tracks_key("lab", "rig1-3")),
                      (alive_token_key("lab", "*", "**"), alive_token_key("lab", "r", "s-1")),
                      (measurements_key("lab", "*"), measurements_key("lab", "rig1"))):
        assert zenoh.KeyExpr(wild).intersects(zenoh.KeyExpr(key)), (wild, key)
    assert not zenoh.KeyExpr(audio_key("lab", "*")).intersects(
        zenoh.KeyExpr(status_key("lab", "rig1")))


@pytest.mark.parametrize("name", ["", "a/b", "a*", "x y", "q?", "$z", "h#"])
def test_a_name_must_be_one_key_chunk(name: str) -> None:
    with pytest.raises(ValueError, match="site name"):
        check_key_name("site", name)
    assert check_key_name("array", "rig-1_a") == "rig-1_a"
