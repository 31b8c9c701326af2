"""ArrayPlacement: the site frame <-> array frame conversions, against geo's convention."""

import numpy as np
import pytest

from adapters.placement import ArrayPlacement, placement_from_geodetic
from adapters.session import Site
from gcs_plugin.cues.geo import array_to_enu


def test_rotation_matches_geo_convention() -> None:
    pl = ArrayPlacement("a", 3.0, -2.0, 1.5, yaw_deg=37.0)
    site = Site(name="s", lat=0.0, lon=0.0, alt_amsl=0.0, yaw_deg=37.0)
    v = np.array([[1.0, 2.0, 3.0], [-4.0, 0.5, 0.0]])
    np.testing.assert_allclose(pl.dir_to_site(v), array_to_enu(v, site), atol=1e-12)


def test_round_trip_and_yaw_90() -> None:
    pl = ArrayPlacement("a", 10.0, 20.0, 2.0, yaw_deg=90.0)
    # +y of the array points east at yaw 90
    np.testing.assert_allclose(pl.dir_to_site(np.array([0.0, 1.0, 0.0])), [1.0, 0.0, 0.0],
                               atol=1e-12)
    p = np.array([[5.0, -7.0, 12.0]])
    np.testing.assert_allclose(pl.to_array(pl.to_site(p)), p, atol=1e-12)
    np.testing.assert_allclose(pl.to_site(np.zeros(3)), [10.0, 20.0, 2.0])


def test_dict_round_trip_and_errors() -> None:
    pl = ArrayPlacement("b", 1.0, 2.0, 3.0, -45.0)
    assert ArrayPlacement.from_dict(pl.to_dict()) == pl
    with pytest.raises(ValueError, match="yaw_deg"):
        ArrayPlacement("b", yaw_deg=400.0)
    with pytest.raises(ValueError, match="north_m"):
        ArrayPlacement.from_dict({"id": "b", "north_m": "x"})
    with pytest.raises(ValueError, match="non-empty"):
        ArrayPlacement("")


def test_geodetic_offset_is_enu() -> None:
    # 0.001 deg of latitude north of the site is about 110.6 m north
    pl = placement_from_geodetic("c", 1.001, 103.0, 12.0, 0.0, 1.0, 103.0, 10.0)
    assert abs(pl.east_m) < 0.01
    assert pl.north_m == pytest.approx(110.6, abs=0.5)
    assert pl.up_m == pytest.approx(2.0, abs=0.01)
