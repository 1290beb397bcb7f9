"""Point-to-shape distances, checked against hand-computed values and brute-force sampling."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.messages import Shape
from common.robot import pose_matrix
from common.shapes import bounding_radius, distance_to_shape, nearest_owner


def _shape(kind, size, pose=None, owner="a"):
    return Shape(owner=owner, kind=kind, world_from_shape=np.eye(4) if pose is None else pose, size_m=size, reflectance=0.5)


def test_hand_computed():
    pts = np.array([[0, 0, 2.0], [3, 0, 0], [0, 0, 0]])
    assert distance_to_shape(pts, _shape("sphere", [1, 0, 0])) == pytest.approx([1, 2, -1])
    assert distance_to_shape(pts, _shape("capsule", [0.5, 2, 0])) == pytest.approx([0.5, 2.5, -0.5])
    assert distance_to_shape(pts, _shape("cylinder", [0.5, 2, 0])) == pytest.approx([1, 2.5, -0.5])
    assert distance_to_shape(pts, _shape("box", [2, 2, 2])) == pytest.approx([1, 2, -1])
    corner = np.array([[2.0, 2.0, 2.0]])
    assert distance_to_shape(corner, _shape("box", [2, 2, 2]))[0] == pytest.approx(np.sqrt(3))


def test_pose_is_applied():
    pose = np.eye(4)
    pose[:3, 3] = [1, 2, 3]
    pose[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    s = _shape("box", [4, 2, 2], pose)
    # local x (length 4) is world y after the rotation
    assert distance_to_shape(np.array([[1, 2 + 2.5, 3]]), s)[0] == pytest.approx(0.5)
    assert distance_to_shape(np.array([[1 + 1.5, 2, 3]]), s)[0] == pytest.approx(0.5)


def _surface_samples(kind, size, n=4000):
    """Points exactly on the shape's surface, sampled analytically."""
    rng = np.random.default_rng(1)
    if kind == "box":
        p = rng.uniform(-0.5, 0.5, size=(n, 3)) * size
        axis = rng.integers(0, 3, n)
        p[np.arange(n), axis] = np.sign(rng.uniform(-1, 1, n)) * np.asarray(size)[axis] / 2
        return p
    r = size[0]
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    if kind == "sphere":
        return u * r
    half = size[1] / 2
    if kind == "capsule":
        side = np.c_[r * np.cos(t := rng.uniform(0, 2 * np.pi, n)), r * np.sin(t), rng.uniform(-half, half, n)]
        caps = u * r + np.c_[np.zeros(n), np.zeros(n), np.where(u[:, 2] > 0, half, -half)]
        return np.r_[side, caps]
    t = rng.uniform(0, 2 * np.pi, n)
    side = np.c_[r * np.cos(t), r * np.sin(t), rng.uniform(-half, half, n)]
    rr = r * np.sqrt(rng.uniform(0, 1, n))
    caps = np.c_[rr * np.cos(t), rr * np.sin(t), np.where(rng.uniform(size=n) > 0.5, half, -half)]
    return np.r_[side, caps]


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(["sphere", "capsule", "cylinder", "box"]), st.floats(0.05, 1.0), st.floats(0.05, 2.0),
       st.lists(st.floats(-3, 3), min_size=3, max_size=3))
def test_distance_is_exact_on_the_surface_and_bounded_by_it(kind, r, length, p):
    size = {"sphere": [r, 0, 0], "capsule": [r, length, 0], "cylinder": [r, length, 0], "box": [r, length, r * 0.7]}[kind]
    s = _shape(kind, size)
    surface = _surface_samples(kind, size)
    assert np.abs(distance_to_shape(surface, s)).max() < 1e-9
    point = np.array([p])
    mine = distance_to_shape(point, s)[0]
    brute = np.linalg.norm(surface - point, axis=1).min()
    if mine >= 0:  # the true distance is at most the distance to any surface sample, and close to the nearest
        assert mine <= brute + 1e-9
        assert brute - mine < 0.15
    else:
        assert -mine <= brute + 1e-9


def test_nearest_owner():
    shapes = [_shape("sphere", [0.1, 0, 0], owner="ball"), _shape("box", [1, 1, 1], np.diag([1, 1, 1, 1.0]) + np.pad(np.array([[0, 0, 0, 5]]), ((2, 1), (0, 0)))[:4], owner="box")]
    owners, d = nearest_owner(np.array([[0, 0, 0.3], [0, 0, 5.6]]), shapes)
    assert owners == ["ball", "box"] and d == pytest.approx([0.2, 0.1])
    assert nearest_owner(np.zeros((2, 3)), [])[0] == ["", ""]


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["sphere", "capsule", "cylinder", "box"]))
def test_support_is_the_farthest_reach_of_the_shape(seed, kind):
    """support(shape, u) is the largest p.u over the shape: no inside point beyond it, and the
    points just short of it along u, at the right place, lie inside."""
    from common.shapes import support

    rng = np.random.default_rng(seed)
    pose = pose_matrix(rng.uniform(-1, 1, 3), rng.uniform(-np.pi, np.pi, 3))
    size = {"sphere": [0.2, 0, 0], "capsule": [0.1, 0.4, 0], "cylinder": [0.15, 0.3, 0], "box": list(rng.uniform(0.05, 0.5, 3))}[kind]
    shape = Shape(owner="a", kind=kind, world_from_shape=pose, size_m=size, reflectance=0.5)
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    h = support(shape, u)
    pts = pose[:3, 3] + rng.uniform(-0.6, 0.6, (40000, 3))
    inside = pts[distance_to_shape(pts, shape) <= 0.0]
    assert inside.size and np.max(inside @ u) <= h + 1e-9
    if kind == "box":  # a corner is rarely sampled: the corner towards u attains the support
        corner = pose[:3, 3] + pose[:3, :3] @ (np.sign(pose[:3, :3].T @ u) * np.asarray(size) / 2.0)
        assert abs(distance_to_shape(corner[None], shape)[0]) < 1e-9 and corner @ u == pytest.approx(h)
    else:
        assert np.max(inside @ u) >= h - 0.05  # and the samples come close to it


def test_support_hand_computed():
    from common.shapes import support

    diag = np.ones(3) / np.sqrt(3.0)
    assert support(_shape("box", [1.0, 1.0, 1.0]), diag) == pytest.approx(1.5 / np.sqrt(3.0))
    assert support(_shape("sphere", [0.3, 0, 0], pose_matrix([1.0, 2.0, 3.0], [0, 0, 0])), np.array([0.0, 0.0, -1.0])) == pytest.approx(-3.0 + 0.3)
    assert support(_shape("capsule", [0.1, 0.4, 0]), np.array([0.0, 0.0, 1.0])) == pytest.approx(0.2 + 0.1)
    assert support(_shape("cylinder", [0.1, 0.4, 0]), np.array([1.0, 0.0, 0.0])) == pytest.approx(0.1)
    assert support(_shape("cylinder", [0.1, 0.4, 0]), np.array([0.0, 0.0, -1.0])) == pytest.approx(0.2)


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(["sphere", "capsule", "cylinder", "box"]), st.floats(0.01, 1.0), st.floats(0.01, 2.0))
def test_bounding_radius_holds_the_whole_shape_and_is_reached(kind, r, length):
    size = {"sphere": [r, 0, 0], "capsule": [r, length, 0], "cylinder": [r, length, 0], "box": [r, length, r * 0.7]}[kind]
    surface = _surface_samples(kind, size)
    radius = bounding_radius(_shape(kind, size))
    reach = np.linalg.norm(surface, axis=1)
    assert reach.max() <= radius + 1e-9
    far = {"sphere": [r, 0, 0], "capsule": [0, 0, length / 2 + r], "cylinder": [r, 0, length / 2], "box": [r / 2, length / 2, r * 0.35]}[kind]
    assert abs(distance_to_shape(np.array([far]), _shape(kind, size))[0]) < 1e-9 and np.linalg.norm(far) == pytest.approx(radius)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_attribution_equals_measuring_every_point_against_every_shape(seed):
    from deploy.observe import ATTRIBUTION_M, attributed

    rng = np.random.default_rng(seed)
    kinds = ["sphere", "capsule", "cylinder", "box"]
    shapes = []
    for i in range(int(rng.integers(1, 6))):
        kind = kinds[int(rng.integers(0, 4))]
        size = {"sphere": [0.05, 0, 0], "capsule": [0.05, 0.3, 0], "cylinder": [0.09, 0.08, 0], "box": list(rng.uniform(0.02, 0.4, 3))}[kind]
        shapes.append(_shape(kind, size, pose_matrix(rng.uniform(-1, 1, 3), rng.uniform(-np.pi, np.pi, 3)), owner=f"a{i % 3}"))
    pts = rng.uniform(-1.3, 1.3, (400, 3))
    owners, dist = nearest_owner(pts, shapes)
    owners = np.asarray(owners)
    near = dist <= ATTRIBUTION_M
    brute = {o: near & (owners == o) for o in set(owners[near].tolist())}
    got = attributed(pts, shapes)
    assert got.keys() == brute.keys() and all(np.array_equal(got[o], brute[o]) for o in got)
