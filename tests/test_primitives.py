"""Primitive classes from superquadric parameters, and part descriptors."""

import numpy as np
import pytest

from planner.perception.primitives import PRIMITIVES, classify_primitive, describe_parts, equivalent_scale
from planner.perception.superquadric import Superquadric


def sq(scale, shape, taper=(0.0, 0.0), bend=(0.0, 0.0), translation=(0.0, 0.0, 0.0)):
    return Superquadric(
        scale=np.array(scale, float),
        shape=np.array(shape, float),
        rotation=np.eye(3),
        translation=np.array(translation, float),
        taper=np.array(taper, float),
        bend=np.array(bend, float),
    )


@pytest.mark.parametrize(
    "params, expected",
    [
        (((0.03, 0.03, 0.03), (1.0, 1.0)), "sphere"),
        (((0.02, 0.03, 0.06), (1.0, 1.0)), "ellipsoid"),
        (((0.03, 0.03, 0.06), (0.1, 1.0)), "cylinder"),
        (((0.03, 0.04, 0.06), (0.1, 0.1)), "box"),
        (((0.08, 0.06, 0.005), (0.1, 0.1)), "flat_box"),
        (((0.10, 0.10, 0.01), (0.1, 1.0)), "flat_box"),
        (((0.012, 0.010, 0.10), (0.1, 1.0)), "cylinder"),  # a stick is thin twice over: not flat
        (((0.03, 0.03, 0.06), (0.1, 1.0), (0.5, 0.5)), "tapered_cylinder"),
        (((0.03, 0.04, 0.06), (0.1, 0.1), (0.5, 0.0)), "tapered_box"),
        (((0.006, 0.006, 0.04), (0.2, 1.0), (0.0, 0.0), (20.0, 0.0)), "bent_cylinder"),
        (((0.085, 0.085, 0.06), (0.1, 2.0)), "box"),  # a cube fitted as its rhombic twin
        (((0.03, 0.05, 0.06), (0.1, 1.8)), "box"),  # a rhombic prism: straight-edged too
        (((0.085, 0.085, 0.018), (0.1, 2.0)), "box"),  # a 12 x 12 x 3.6 cm slab as its rhombic twin
    ],
)
def test_classes(params, expected):
    assert classify_primitive(sq(*params)) == expected
    assert expected in PRIMITIVES


def test_slight_bend_is_not_bent():
    # 2 1/m over a 4 cm half-length bends the axis by 0.08 rad: a straight cylinder.
    assert classify_primitive(sq((0.01, 0.01, 0.04), (0.2, 1.0), bend=(2.0, 0.0))) == "cylinder"


def test_descriptors_are_relative_and_rotation_free_about_z():
    body = sq((0.04, 0.04, 0.05), (0.1, 1.0))
    handle = sq((0.006, 0.006, 0.03), (0.2, 1.0), translation=(0.06, 0.0, 0.0))
    rng = np.random.default_rng(0)
    pts_body = body.sample_surface(500, rng)
    pts_handle = handle.sample_surface(200, rng)
    d_body, d_handle = describe_parts([body, handle], ["cylinder", "cylinder"], [pts_body, pts_handle])
    assert d_body.volume_fraction > 0.9 > d_handle.volume_fraction
    assert pytest.approx(d_body.volume_fraction + d_handle.volume_fraction) == 1.0
    assert d_handle.radial > d_body.radial
    assert 0.0 <= d_handle.height <= 1.0
    np.testing.assert_allclose(d_handle.size, [0.03, 0.006, 0.006])
    # Turning the whole object about the vertical axis changes no descriptor.
    c, s = np.cos(1.1), np.sin(1.1)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    d2 = describe_parts([body, handle], ["cylinder", "cylinder"], [pts_body @ rz.T, pts_handle @ rz.T])
    assert d2[1].radial == pytest.approx(d_handle.radial, rel=1e-9)
    assert d2[1].height == pytest.approx(d_handle.height, rel=1e-9)
    assert type(d_handle).from_dict(d_handle.to_dict()).to_dict() == d_handle.to_dict()


def test_a_cube_has_the_same_descriptor_whichever_twin_its_fit_chose():
    """A cube of half-side 6 cm: fitted as a square cross-section, or as the rhombus turned 45 degrees
    whose semi-axes are the half-diagonals (what real cube meshes gave)."""
    square = sq((0.06, 0.06, 0.06), (0.1, 0.1))
    rhombus = sq((0.06 * np.sqrt(2.0), 0.06 * np.sqrt(2.0), 0.06), (0.1, 2.0))
    assert np.allclose(equivalent_scale(rhombus), [0.06, 0.06, 0.06])
    assert np.allclose(equivalent_scale(square), square.scale)
    pts = [np.random.default_rng(0).normal(size=(50, 3)) * 0.05]
    d_square = describe_parts([square], ["box"], pts)[0]
    d_rhombus = describe_parts([rhombus], ["box"], pts)[0]
    assert np.allclose(d_square.size, d_rhombus.size)
    # an elongated rhombus is a genuine rhombic prism: its semi-axes stay
    assert np.allclose(equivalent_scale(sq((0.03, 0.05, 0.06), (0.1, 1.8))), [0.03, 0.05, 0.06])


def test_cube_meshes_are_boxes():
    import trimesh

    from planner.perception.fitting import fit_superquadric
    from sim.sensors import laser

    for side in (0.04, 0.12):
        cube = trimesh.creation.box(extents=(side, side, side))
        fit = fit_superquadric(laser(cube, 3000, rng=1).points, rng=0)
        assert classify_primitive(fit) == "box"
        assert np.allclose(equivalent_scale(fit), side / 2, rtol=0.08)
