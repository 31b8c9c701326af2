"""Array frame <-> WGS84 with the site's yaw, against known offsets and as a round trip."""

from __future__ import annotations

import dataclasses

import numpy as np
import pymap3d
import pytest

from adapters.clock import Utc
from adapters.session import Site
from gcs_plugin.cues.geo import (
    array_to_enu,
    enu_to_array,
    enu_to_geodetic,
    geodetic_to_enu,
    track_to_fix,
)
from gcs_plugin.types import Track, TrackStatus

SITE0 = Site(name="s", lat=47.397742, lon=8.545594, alt_amsl=488.0, yaw_deg=0.0)


def test_known_offsets_with_yaw():
    # north 1000 m at yaw 0: latitude grows by 1000 m / meridian radius (WGS84 at 47.4 deg)
    lat, lon, alt = enu_to_geodetic(np.array([0.0, 1000.0, 0.0]), SITE0)
    a, e2 = 6378137.0, 6.69437999014e-3
    phi = np.radians(SITE0.lat)
    m_radius = a * (1 - e2) / (1 - e2 * np.sin(phi) ** 2) ** 1.5
    # the site is 488 m above the ellipsoid: the arc radius is M + h
    assert abs((float(lat) - SITE0.lat) - np.degrees(1000.0 / (m_radius + 488.0))) < 2e-8
    assert abs(float(lon) - SITE0.lon) < 1e-9
    # yaw 90: the array's +y axis points east, +x points south
    site90 = Site(name="s", lat=SITE0.lat, lon=SITE0.lon, alt_amsl=488.0, yaw_deg=90.0)
    assert np.allclose(array_to_enu(np.array([0.0, 100.0, 5.0]), site90), [100.0, 0.0, 5.0])
    assert np.allclose(array_to_enu(np.array([100.0, 0.0, 0.0]), site90), [0.0, -100.0, 0.0])
    lat9, lon9, alt9 = enu_to_geodetic(np.array([0.0, 100.0, 5.0]), site90)
    e, n, u = pymap3d.geodetic2enu(lat9, lon9, alt9, SITE0.lat, SITE0.lon, 488.0)
    assert np.allclose([e, n, u], [100.0, 0.0, 5.0], atol=1e-6)


@pytest.mark.parametrize("yaw", [0.0, 30.0, -135.0, 359.0])
def test_round_trip(yaw):
    site = Site(name="s", lat=-33.9, lon=151.2, alt_amsl=20.0, yaw_deg=yaw)
    rng = np.random.default_rng(1)
    p = rng.uniform(-500, 500, size=(50, 3))
    lat, lon, alt = enu_to_geodetic(p, site)
    assert lat.shape == (50,)
    back = geodetic_to_enu(lat, lon, alt, site)
    assert np.allclose(back, p, atol=1e-6)
    assert np.allclose(enu_to_array(array_to_enu(p, site), site), p)


def test_bad_shapes_and_values_are_named():
    with pytest.raises(ValueError, match=r"\(3,\) or \(K, 3\)"):
        enu_to_geodetic(np.zeros(4), SITE0)
    with pytest.raises(ValueError, match="non-finite"):
        enu_to_geodetic(np.array([np.nan, 0, 0]), SITE0)


def test_track_to_fix_predicts_and_rotates():
    site = Site(name="s", lat=SITE0.lat, lon=SITE0.lon, alt_amsl=488.0, yaw_deg=90.0)
    P = np.diag([1.0, 4.0, 9.0, 0.25, 0.25, 0.25])
    tr = Track(track_id=1, t=2.0, x=np.array([0.0, 10.0, 20.0, 0.0, 2.0, 1.0]), P=P, xi=1.0,
               xi_bar=1.0, status=TrackStatus.CONFIRMED, utc=Utc.parse("2026-05-01T12:00:02Z"))
    fix = track_to_fix(tr, site, at=Utc.parse("2026-05-01T12:00:03Z"))  # 1 s ahead
    want = enu_to_geodetic(np.array([0.0, 12.0, 21.0]), site)
    assert np.allclose([fix.lat_deg, fix.lon_deg, fix.alt_amsl_m], want, atol=1e-9)
    assert np.allclose(fix.vel_enu_m_s, [2.0, 0.0, 1.0])
    # array x (var 1 + 0.25) is south-north in ENU, array y (var 4 + 0.25) is east
    assert np.allclose(np.diag(fix.pos_cov_enu_m2), [4.25, 1.25, 9.25])
    assert fix.age_s == 1.0 and fix.t_s == 3.0
    assert fix.utc == Utc.parse("2026-05-01T12:00:03Z")
    with pytest.raises(ValueError, match="no UTC"):
        track_to_fix(dataclasses.replace(tr, utc=None), site)
