"""Sites from pair times, and the attitude convention poses are read and written in."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

import numpy as np
import pytest
from camera_fixtures import stereo_cahv

from roverpipeline.tasks.place import chosen_sites
from rovervision.place import FramePose, PairTime, attitude_deg, group_sites, site_from_rover
from rovervision.place.poses import level_rotation

T0 = datetime(2023, 8, 24, 3, 15, tzinfo=timezone.utc)


def _pair(name: str, minutes: float, station: str = "d32") -> PairTime:
    return PairTime(name, T0 + timedelta(minutes=minutes), station)


def test_a_gap_longer_than_the_limit_starts_a_new_site():
    sites = group_sites(
        [_pair("c", 130), _pair("a", 0), _pair("b", 12), _pair("d", 140)], max_gap_s=3600
    )
    assert list(sites.values()) == [["a", "b"], ["c", "d"]]
    assert list(sites) == ["d32-20230824T031500", "d32-20230824T052500"]


def test_stations_never_share_a_site():
    sites = group_sites([_pair("a", 0), _pair("b", 5, "gnh"), _pair("c", 10)])
    assert sorted(sites.values()) == [["a", "c"], ["b"]]


def test_a_site_is_chosen_by_id_or_by_a_window_of_its_first_pair():
    pairs = [_pair("a", 0), _pair("b", 12), _pair("c", 200)]
    sites = group_sites(pairs)
    times = {p.pair_id: p.left_time for p in pairs}
    _, second = list(sites)
    assert chosen_sites(sites, times, None) == sites
    assert chosen_sites(sites, times, second) == {second: ["c"]}
    window = "2023-08-24T06:00:00+00:00/2023-08-24T07:00:00+00:00"
    assert chosen_sites(sites, times, window) == {second: ["c"]}
    with pytest.raises(LookupError, match="no site 'x'"):
        chosen_sites(sites, times, "x")


def test_attitude_reads_back_what_made_the_rotation():
    rotation = site_from_rover(37.0, -4.5, 2.25)
    assert np.allclose(rotation @ rotation.T, np.eye(3))
    assert np.allclose(attitude_deg(rotation), (37.0, -4.5, 2.25))
    assert np.allclose(attitude_deg(level_rotation(3.0, -1.0)), (0.0, 3.0, -1.0))


def test_pitch_is_positive_nose_down_and_roll_positive_left_side_up():
    nose = site_from_rover(0.0, 10.0, 0.0) @ np.array([1.0, 0, 0])
    left = site_from_rover(0.0, 0.0, 10.0) @ np.array([0, 1.0, 0])
    assert nose[2] < 0 and left[2] > 0


def test_a_pose_moves_rover_points_and_cameras_alike():
    rotation, position = site_from_rover(90.0, 0.0, 0.0), np.array([1.0, 2.0, 0.5])
    pose = FramePose("p", rotation, position)
    assert np.allclose(pose.to_site(np.array([[1.0, 0, 0]])), [[1.0, 3.0, 0.5]])
    model = stereo_cahv()[0]
    moved = pose.camera(model)
    assert np.allclose(moved.center, pose.to_site(model.center[None])[0])
