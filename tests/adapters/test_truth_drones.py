"""truth.csv of several drones: the drone column round-trips, old files read as before."""

from __future__ import annotations

import numpy as np
import pytest

from adapters.session import SessionError, Truth, read_truth, write_truth


def _one(offset: float, n: int = 5) -> Truth:
    t = np.arange(n) / 10.0
    pos = np.stack([t + offset, 2 * t, np.full(n, 3.0 + offset)], axis=1)
    return Truth(t=t, pos=pos, present=np.arange(n) != 2)


def test_a_truth_of_two_drones_round_trips_with_its_drone_column(tmp_path):
    truth = Truth.of_drones([_one(0.0), _one(10.0)])
    write_truth(truth, tmp_path / "truth.csv")
    lines = (tmp_path / "truth.csv").read_text().splitlines()
    assert lines[0] == "t,x,y,z,present,drone"
    assert lines[1].endswith(",0") and lines[2].endswith(",1")  # by time, then drone
    back = read_truth(tmp_path / "truth.csv")
    assert back.drones == (0, 1)
    for i, off in enumerate((0.0, 10.0)):
        d = back.for_drone(i)
        assert d.drone is None
        np.testing.assert_allclose(d.pos, _one(off).pos, atol=1e-6)
        np.testing.assert_array_equal(d.present, _one(off).present)
        np.testing.assert_allclose(d.position_at(0.15), _one(off).position_at(0.15), atol=1e-6)


def test_an_old_truth_csv_reads_as_before(tmp_path):
    (tmp_path / "a.csv").write_text("t,x,y,z,present\n0,1,2,3,1\n0.1,1.5,2,3,0\n")
    (tmp_path / "b.csv").write_text("t,x,y,z\n0,1,2,3\n0.1,1.5,2,3\n")
    a, b = read_truth(tmp_path / "a.csv"), read_truth(tmp_path / "b.csv")
    assert a.drone is None and b.drone is None and a.drones == (0,)
    assert a.present.tolist() == [True, False] and b.present.tolist() == [True, True]
    np.testing.assert_allclose(a.position_at(0.05), [1.25, 2, 3])
    assert a.for_drone(0) is a
    write_truth(a, tmp_path / "c.csv")  # and writes back without a drone column
    assert (tmp_path / "c.csv").read_text().splitlines()[0] == "t,x,y,z,present"


def test_a_truth_of_several_drones_asks_for_one_before_interpolating():
    truth = Truth.of_drones([_one(0.0), _one(1.0)])
    with pytest.raises(ValueError, match="for_drone"):
        truth.position_at(0.1)
    with pytest.raises(ValueError, match="for_drone"):
        truth.present_at(0.1)
    with pytest.raises(ValueError, match=r"no drone 2; drones: \[0, 1\]"):
        truth.for_drone(2)


@pytest.mark.parametrize("body, message", [
    ("0,0,0,0,1,0\n0,0,0,0,1,-1\n", "row 3, column drone"),
    ("0,0,0,0,1,0\n0,0,0,0,1,0.5\n", "row 3, column drone"),
    ("0.1,0,0,0,1,0\n0,0,0,0,1,0\n", "not strictly increasing for drone 0"),
])
def test_a_bad_drone_column_is_named(tmp_path, body, message):
    (tmp_path / "truth.csv").write_text("t,x,y,z,present,drone\n" + body)
    with pytest.raises(SessionError, match=message):
        read_truth(tmp_path / "truth.csv")
