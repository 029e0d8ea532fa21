"""Collision spheres generated from a URDF's collision geometry (bunny.robots.spheregen)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bunny.robots.spheregen import FitSettings, SphereFitError, collision_pieces, fit_urdf, fit_urdf_cached, measure

CUBE_OBJ = """v -0.02 -0.02 -0.02\nv 0.02 -0.02 -0.02\nv 0.02 0.02 -0.02\nv -0.02 0.02 -0.02
v -0.02 -0.02 0.02\nv 0.02 -0.02 0.02\nv 0.02 0.02 0.02\nv -0.02 0.02 0.02
f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\nf 2 3 7\nf 2 7 6\nf 3 4 8\nf 3 8 7\nf 4 1 5\nf 4 5 8
"""


def _urdf(tmp_path: Path, upper_geometry: str = '<cylinder radius="0.03" length="0.2"/>') -> Path:
    """Two links: a base box with a welded second box overlapping it, an arm link with a
    cylinder beside a mesh (a 4 cm cube) at its end."""
    (tmp_path / "cube.obj").write_text(CUBE_OBJ)
    urdf = tmp_path / "robot.urdf"
    urdf.write_text(f"""<robot name="probe">
  <link name="base">
    <collision><geometry><box size="0.12 0.08 0.06"/></geometry></collision>
    <collision><origin xyz="0.05 0 0.03"/><geometry><box size="0.06 0.06 0.06"/></geometry></collision>
  </link>
  <link name="upper">
    <collision><origin xyz="0 0 0.1"/><geometry>{upper_geometry}</geometry></collision>
    <collision><origin xyz="0 0 0.24"/><geometry><mesh filename="cube.obj"/></geometry></collision>
  </link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="upper"/><origin xyz="0 0 0.05"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>""")
    return urdf


SETTINGS = FitSettings(margin_m=0.02, max_per_link=16, max_samples=1500)


def test_every_surface_point_is_within_the_margin_of_a_sphere_that_lies_inside_the_geometry(tmp_path: Path) -> None:
    urdf = _urdf(tmp_path)
    spheres, fits = fit_urdf(urdf, SETTINGS)
    assert {f.link for f in fits} == {"base", "upper"}
    for fit in fits:
        assert fit.covered and fit.worst_gap_m <= SETTINGS.margin_m, fit
        assert 1 <= fit.spheres <= SETTINGS.max_per_link
    pieces = collision_pieces(urdf)
    for s in spheres:  # inside: the centre is at least its radius deep in one piece of its link
        c = np.array([s.center_m])
        depth = max(float(p.depth((c - p.T_link_piece[:3, 3]) @ p.T_link_piece[:3, :3])[0]) for p in pieces[s.link])
        assert s.radius_m <= depth + 1e-9
    # measured on fresh, denser samples (another seed): between the fit's own samples a gap may
    # exceed the margin by up to their spacing, no more
    spacing = {f.link: f.spacing_m for f in fits}
    again = measure(spheres, pieces, FitSettings(margin_m=0.02, max_samples=3000, seed=7))
    assert all(f.worst_gap_m <= SETTINGS.margin_m + spacing[f.link] for f in again.values()), again


def test_a_bound_too_small_for_the_margin_is_reported_not_hidden(tmp_path: Path) -> None:
    _, fits = fit_urdf(_urdf(tmp_path), FitSettings(margin_m=0.002, max_per_link=2, max_samples=1500))
    upper = next(f for f in fits if f.link == "upper")
    assert upper.spheres == 2 and not upper.covered and upper.worst_gap_m > 0.002


def test_the_same_urdf_gives_the_same_spheres_and_the_cache_keys_on_content(tmp_path: Path) -> None:
    urdf = _urdf(tmp_path)
    cache = tmp_path / "cache"
    first, _, cached = fit_urdf_cached(urdf, SETTINGS, cache)
    again, _, cached_again = fit_urdf_cached(urdf, SETTINGS, cache)
    assert not cached and cached_again and again == first
    (tmp_path / "cube.obj").write_text(CUBE_OBJ.replace("0.02", "0.025"))  # a mesh changes: refitted
    changed, _, cached_changed = fit_urdf_cached(urdf, SETTINGS, cache)
    assert not cached_changed and changed != first


def test_a_urdf_that_does_not_load_or_a_geometry_it_cannot_fit_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'>")
    with pytest.raises(SphereFitError, match=r"bad\.urdf"):
        fit_urdf(bad, SETTINGS)
    missing = _urdf(tmp_path, '<mesh filename="nowhere.obj"/>')
    with pytest.raises(SphereFitError, match=r"robot\.urdf"):
        fit_urdf(missing, SETTINGS)
