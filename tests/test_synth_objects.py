"""Rocks of the synthetic sites: the near field's, and the far field's out to 25 m."""

from __future__ import annotations

import numpy as np
import pytest

import roverpipeline.synth.terrain as terrain_module
from roverpipeline.synth.objects import (
    ARTIFACT,
    ROCK,
    place_objects,
    sample_rock_sizes,
    share_at_least,
)
from roverpipeline.synth.terrain import make_terrain


@pytest.fixture(scope="module")
def terrain():
    """A small fine mesh without craters (so no ejecta blocks): the rocks lie on its coarse
    ground as well as they would on a full site's."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(terrain_module, "sample_craters", lambda *args: ())
        return make_terrain(
            np.random.default_rng(7), path=np.zeros((1, 2)), half_size=4.0, fine_half=2.0
        )


def _rocks(objects) -> tuple[np.ndarray, np.ndarray]:
    rocks = [o for o in objects.objects if o.cls == ROCK]
    return np.array([o.centroid[:2] for o in rocks]), np.array([o.size_m for o in rocks])


def test_the_far_field_holds_the_near_fields_large_rocks_as_densely(terrain):
    """Beyond the site's 14 m half-size, out to 25 m, rocks of 10 cm and more lie as densely
    as they do nearer, and no smaller ones: they would be a few pixels across there."""
    path = np.zeros((1, 2))
    near = place_objects(np.random.default_rng(3), terrain, path, far_half_size=0.0)
    both = place_objects(np.random.default_rng(3), terrain, path)
    near_xy, near_size = _rocks(near)
    xy, size = _rocks(both)
    # the near field's rocks are the same rocks: the far ones draw from their own generator
    np.testing.assert_array_equal(xy[: len(near_xy)], near_xy)
    np.testing.assert_array_equal(size[: len(near_size)], near_size)
    far = np.abs(xy).max(axis=1) > 14.5  # centroids lie a little off the drawn centre
    assert far[len(near_xy) :].mean() > 0.95 and not far[: len(near_xy)].any()
    assert np.abs(xy).max() <= 25.5 and size[far].min() >= 0.1
    inner = (np.abs(near_xy).max(axis=1) < 13.0) & (near_size >= 0.1)
    density_near = inner.sum() / 26.0**2
    density_far = far.sum() / (50.0**2 - 29.0**2)
    assert density_far == pytest.approx(density_near, rel=0.25)


def test_the_share_of_large_rocks_is_that_of_the_drawn_sizes():
    sizes = sample_rock_sizes(np.random.default_rng(0), 200_000)
    for size in (0.05, 0.1, 0.4):
        assert share_at_least(size) == pytest.approx(np.mean(sizes >= size), rel=0.03)
    assert sample_rock_sizes(np.random.default_rng(0), 1000, d_min=0.1).min() >= 0.1


def test_every_object_has_its_own_id_and_the_far_rocks_leave_the_lander_alone(terrain):
    """The far rocks come after the lander: they number on from it (a rock had taken the
    lander's id, and the truth tables called the lander a rock), and none lies in it."""
    path = np.zeros((1, 2))
    placed = place_objects(np.random.default_rng(3), terrain, path, lander=True, first_id=5)
    ids = [o.instance_id for o in placed.objects]
    assert len(set(ids)) == len(ids) and min(ids) == 5
    assert set(np.unique(placed.instance)) == set(ids)  # every triangle is an object's
    (lander,) = [o for o in placed.objects if o.cls == ARTIFACT]
    xy, size = _rocks(placed)
    far = np.abs(xy).max(axis=1) > 14.5
    gap = np.hypot(*(xy[far] - np.array(lander.centroid[:2])).T) - size[far] / 2
    assert gap.min() >= lander.size_m / 2 - 0.3  # a rock's centroid sits a little off its draw
