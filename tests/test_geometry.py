import math

import pytest
import torch

from formation.sim.geometry import (
    closest_approach_distance,
    push_out_of_discs,
    segment_point_distance,
    smallest_k,
    to_body_frame,
)


def seg_dist(p0, p1, c):
    return float(
        segment_point_distance(torch.tensor([[p0]]), torch.tensor([[p1]]), torch.tensor([[c]]))[
            0, 0, 0
        ]
    )


def test_body_frame():
    v = torch.tensor([[0.0, 1.0]])
    assert torch.allclose(
        to_body_frame(v, torch.tensor([math.pi / 2])), torch.tensor([[1.0, 0.0]]), atol=1e-6
    )
    assert torch.allclose(to_body_frame(v, torch.tensor([0.0])), torch.tensor([[0.0, 1.0]]))


def test_chord_crossing_a_thin_obstacle_is_detected_though_endpoints_are_clear():
    # endpoints 2.5 m from the centre on each side, obstacle radius 1 (+ vehicle radius 1 = 2)
    p0, p1, c = [-2.5, 0.0], [2.5, 0.0], [0.0, 0.0]
    assert math.dist(p0, c) > 2.0 and math.dist(p1, c) > 2.0
    assert seg_dist(p0, p1, c) < 2.0


def test_grazing_and_touching():
    # a segment tangent to the inflated disc: distance exactly the reach, which is not an overlap
    assert seg_dist([-5.0, 2.0], [5.0, 2.0], [0.0, 0.0]) == 2.0
    assert not seg_dist([-5.0, 2.0], [5.0, 2.0], [0.0, 0.0]) < 2.0
    # a hair inside: a collision
    assert seg_dist([-5.0, 1.999], [5.0, 1.999], [0.0, 0.0]) < 2.0
    # the segment ends before the disc: the end point is the closest point
    assert math.isclose(seg_dist([-5.0, 0.0], [-3.0, 0.0], [0.0, 0.0]), 3.0)
    # zero-length segment
    assert math.isclose(seg_dist([1.0, 1.0], [1.0, 1.0], [4.0, 5.0]), 5.0)


def test_closest_approach_of_crossing_vehicles():
    start = torch.tensor([[[-2.0, 0.0], [2.0, 0.0]]])
    end = torch.tensor([[[2.0, 0.0], [-2.0, 0.0]]])  # they swap places: they met in between
    gap = closest_approach_distance(start, end)
    assert float(gap[0, 0, 1]) < 1e-6
    assert float(gap[0, 0, 0]) == 0.0
    # parallel motion keeps the gap
    end = start + torch.tensor([0.0, 5.0])
    assert math.isclose(float(closest_approach_distance(start, end)[0, 0, 1]), 4.0, rel_tol=1e-6)


@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_smallest_k_matches_a_sort(k):
    gen = torch.Generator().manual_seed(k)
    values = torch.rand(6, 5, 7, generator=gen)
    values[0, 0, 2] = float("inf")  # infinite entries come last
    got, index = smallest_k(values, k)
    expected = torch.sort(values, dim=-1).values[..., :k]
    assert torch.equal(got, expected)
    assert torch.equal(torch.gather(values, -1, index), got)


def test_push_out_of_discs_moves_points_radially_to_the_gap_out_of_the_deepest_disc():
    points = torch.tensor([[[0.0, 0.0], [3.0, 0.0], [20.0, 0.0], [0.0, -2.0], [5.5, 0.0]]])
    discs = torch.tensor([[[0.0, 0.0, 5.0], [1.0, 0.0, 2.0]]])
    out = push_out_of_discs(points, discs, 1.0)
    # the centre of disc 0 goes out along +x; (3, 0) lies deeper in disc 0 (3 m) than in disc 1
    # (1 m); (20, 0) is clear; (5.5, 0) lies within the 1 m gap of disc 0
    expected = torch.tensor([[[6.0, 0.0], [6.0, 0.0], [20.0, 0.0], [0.0, -6.0], [6.0, 0.0]]])
    assert torch.allclose(out, expected, atol=1e-6)
    active = torch.ones(1, 5, 2, dtype=torch.bool)
    active[0, 1, 0] = False  # point 1 does not count disc 0: out of disc 1 only, to 2 + 1 m
    out = push_out_of_discs(points, discs, 1.0, active)
    assert torch.allclose(out[0, 1], torch.tensor([4.0, 0.0]))
    assert torch.allclose(out[0, [0, 2, 3, 4]], expected[0, [0, 2, 3, 4]], atol=1e-6)
    active[0, 3] = False  # nothing counts for point 3: it stays inside
    assert torch.equal(push_out_of_discs(points, discs, 1.0, active)[0, 3], points[0, 3])


def test_push_out_of_discs_across_a_direction_keeps_the_along_component():
    points = torch.tensor([[[0.0, 1.0], [3.0, -1.0], [20.0, 0.0], [-4.0, 0.5], [0.0, 0.0]]])
    discs = torch.tensor([[[0.0, 0.0, 5.0]]])
    across = torch.tensor([0.0, 1.0]).expand(1, 5, 2)  # push along +-y, keep x
    out = push_out_of_discs(points, discs, 1.0, across=across)
    expected = torch.tensor(
        [[[0.0, 6.0], [3.0, -math.sqrt(27.0)], [20.0, 0.0], [-4.0, math.sqrt(20.0)], [0.0, 6.0]]]
    )
    assert torch.allclose(out, expected, atol=1e-5)
    # a point sliding along x through the disc stays on its side: y never changes sign
    path = torch.stack((torch.linspace(-7.0, 7.0, 57), torch.full((57,), 0.3)), -1)[None]
    slid = push_out_of_discs(path, discs, 1.0, across=torch.tensor([0.0, 1.0]).expand(1, 57, 2))
    assert bool((slid[0, :, 1] > 0).all())
    assert float(torch.linalg.vector_norm(slid[0], dim=-1).min()) >= 6.0 - 1e-5
