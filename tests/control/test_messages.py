"""Pose's apparent-shape extension: round trip, validation naming the field, extents."""

from __future__ import annotations

import math

import pytest

from control.messages import BadMessage, Pose, decode, encode, json_depth_exceeds

_BASE = b'{"rid": 1, "cam": "cam0", "seq": 0, "t": 1, "x": 0, "y": 0, "phi": 0, "size": 9'


def _with_shape(shape: bytes) -> bytes:
    return _BASE + b', "shape": ' + shape + b"}"


def test_pose_with_shape_round_trips_json() -> None:
    p = Pose(rid=3, cam="cam0", seq=7, t=2.5, x=640.0, y=90.0, phi=0.3, size=9.0,
             shape=(214.65, -9.24, 53.35))  # fmt: skip
    back = decode(Pose, encode(p))
    assert back == p and back.shape == (214.65, -9.24, 53.35)
    assert b'"shape":[214.65,-9.24,53.35]' in encode(p)


def test_shape_is_optional_and_absent_means_isotropic_size() -> None:
    p = decode(Pose, _BASE + b"}")
    assert isinstance(p, Pose) and p.shape is None
    assert p.extent(1.0, 0.0) == p.extent(0.0, 1.0) == 9.0
    assert decode(Pose, _with_shape(b"null")) == p


def test_extent_along_a_direction_is_sqrt_of_the_quadratic_form() -> None:
    p = Pose(rid=1, cam="cam0", seq=0, t=0.0, x=0.0, y=0.0, phi=0.0, size=9.0,
             shape=(225.0, 0.0, 25.0))  # fmt: skip
    assert p.extent(1.0, 0.0) == pytest.approx(15.0)
    assert p.extent(0.0, -2.0) == pytest.approx(5.0)  # the direction is normalised
    assert p.extent(1.0, 1.0) == pytest.approx(math.sqrt((225.0 + 25.0) / 2.0))


@pytest.mark.parametrize(
    ("shape", "field"),
    [
        (b"[NaN, 0, 25]", "shape[0]"),
        (b"[100, Infinity, 25]", "shape[1]"),
        (b"[100, 0, -1]", "shape[2]"),
        (b"[-4, 0, 25]", "shape[0]"),
        (b"[100, 0]", "shape"),
        (b"[100, 60, 25]", "shape"),  # sxy² > sxx syy: n^T S n < 0 for some n
        (b'"round"', "shape"),
    ],
)
def test_bad_shapes_are_rejected_naming_the_field(shape: bytes, field: str) -> None:
    bad = decode(Pose, _with_shape(shape))
    assert isinstance(bad, BadMessage), bad
    assert bad.field == field, bad


def test_a_non_definite_shape_cannot_be_built_either() -> None:
    with pytest.raises(ValueError, match="shape must be positive semi-definite"):
        Pose(rid=1, cam="cam0", seq=0, t=0.0, x=0.0, y=0.0, phi=0.0, shape=(1.0, 2.0, 1.0))


@pytest.mark.parametrize("escaped", [False, True], ids=["plain-strings", "escaped-quote"])
@pytest.mark.parametrize("depth", [31, 32])
def test_json_depth_counts_structure_not_brackets_inside_strings(depth: int, escaped: bool):
    """Both string paths of the depth check (split at quotes; the regex when a string holds
    an escaped quote) agree: brackets inside strings never count, nesting always does."""
    name = '"a\\"[[[[{{"' if escaped else '"a[[[[{{"'
    text = "[" * (depth - 1) + "{" + f'"k": {name}, "v": ["]]]", "{{{{"]' + "}" + "]" * (depth - 1)
    # the list under "v" is one level deeper than the object
    assert json_depth_exceeds(text.encode()) == (depth + 1 > 32)
    assert json_depth_exceeds(("[" * 40 + name + "]" * 40).encode())
    assert not json_depth_exceeds(('{"k": [' + ", ".join([name] * 50) + "]}").encode())
