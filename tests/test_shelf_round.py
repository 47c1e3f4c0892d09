"""One shelf-policy round on plain detections (app.shelf_round): what the frame is searched for, and
that the policy decides with the frame's readings."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_pose_assign import BASE, OTHER, det, fit

from app.pose.dims import Dims
from app.pose.estimate import Detection
from app.shelf_policy import ShelfPolicy
from app.shelf_round import shelf_round, shelf_search

BOXES = [BASE, OTHER]


def present(*epcs: tuple[str, Dims]) -> ShelfPolicy:
    policy = ShelfPolicy()
    for epc, dims in epcs:
        policy.arrived(epc, 1)
        policy.set_dims(epc, dims)
    return policy


class Frame:
    """A frame whose analysis is fixed: records the boxes each round searched it for."""

    def __init__(self, *detections: Detection) -> None:
        self.detections = list(detections)
        self.searched: list[list[Dims]] = []

    def __call__(self, boxes: list[Dims]) -> list[Detection]:
        self.searched.append(list(boxes))
        return self.detections


def test_a_round_without_known_dimensions_searches_nothing():
    policy = ShelfPolicy()
    policy.arrived("A", 1)  # its PML not fetched yet
    frame = Frame()
    _, detections, decisions = shelf_round(policy, frame)
    assert (list(detections), decisions) == ([], {})
    assert frame.searched == []


def test_the_readings_give_a_pattern_that_fits_two_sizes_to_one():
    # p fits BASE and, about as well, OTHER; q, in view, fits OTHER alone (as in the shelf demo's
    # "A2 slides"): by the readings p is BASE's, so both EPCs are posed by their dimensions.
    p = det(fit(BOXES, 0, 0.1), fit(BOXES, 1, 0.5))
    q = det(fit(BOXES, 1, 0.0), at=100.0)
    policy = present(("A", BASE), ("B", OTHER))
    _, detections, decisions = shelf_round(policy, Frame(p, q))
    assert list(detections) == [p, q]
    assert {e: (d.kind, d.pattern, d.rule) for e, d in decisions.items()} == {
        "A": ("pose", 0, "dimensions"),
        "B": ("pose", 1, "dimensions"),
    }
    # Without q, p may be either size's: a candidate of both, posed for neither.
    *_, alone = shelf_round(present(("A", BASE), ("B", OTHER)), Frame(p))
    assert {(d.kind, d.candidates) for d in alone.values()} == {("ambiguous", (0,))}


def test_the_frame_is_searched_for_every_box_that_may_be_in_view():
    # Two boxes of one size and one of another: one entry per box, grouped by size.
    policy = present(("A1", BASE), ("B", OTHER), ("A2", BASE))
    frame = Frame()
    shelf_round(policy, frame)
    assert frame.searched == [[BASE, BASE, OTHER]]
    search = shelf_search(policy)
    assert (search.dims_list, search.size_of_box) == ([BASE, OTHER], [0, 0, 1])


@pytest.mark.parametrize("posed", [False, True])
def test_a_box_whose_tag_went_silent_once_posed_is_searched_for_too(posed):
    # A1 leaves and A2, of its size, arrives. Had A1 been posed, its box may still be in view (a
    # ghost): the frame is searched for two boxes of that size, or the ghost's pattern could be the
    # only one found, and the dimensions rule would give it to A2.
    policy = present(("A1", BASE), ("B", OTHER))
    p = det(fit(BOXES, 0, 0.0))
    r = det(fit(BOXES, 1, 0.0), at=100.0)
    if posed:
        *_, decisions = shelf_round(policy, Frame(p, r))
        assert decisions["A1"].kind == "pose"
    policy.departed("A1")
    policy.arrived("A2", 1)
    policy.set_dims("A2", BASE)
    frame = Frame(p, r)
    shelf_round(policy, frame)
    assert frame.searched == [[OTHER, BASE, BASE] if posed else [OTHER, BASE]]


def test_a_pattern_given_to_a_size_that_is_not_its_likeliest_fit_s_is_reported_at_that_size_s_fit():
    # p fits OTHER best and BASE within the margin; q, in view, fits OTHER clearly better than p does
    # (RIVAL_MARGIN), so the readings give p to BASE alone and BASE's EPC is posed at it. The pose to
    # report is BASE's fit (its height, P and bounds), not p's headline OTHER fit: on clean shelf
    # 4000270 (bench_policy) that put a box 37 mm from where it is.
    base_fit, other_fit = fit(BOXES, 0, 0.9), fit(BOXES, 1, 0.6)
    base_fit.P, other_fit.P = np.array([10.0, 20.0, 75.0]), np.array([14.0, 26.0, 90.0])
    p = det(base_fit, other_fit)
    p = replace(p, P=p.fits[0].P)
    assert p.fits[0] is other_fit and not base_fit.unlikely
    q = det(fit(BOXES, 1, 0.0), at=100.0)
    search, detections, decisions = shelf_round(present(("A", BASE), ("B", OTHER)), Frame(p, q))
    assert (decisions["A"].kind, decisions["A"].pattern) == ("pose", 0)
    reported = search.detection_for(detections[0], BASE)
    assert np.array_equal(reported.P, base_fit.P) and reported.dims == BASE
    assert search.detection_for(detections[0], OTHER) is p  # its likeliest fit: the detection itself
    assert search.detection_for(q, BASE) is q  # no fit of that size: as it is
    policy = present(("A", BASE), ("B", OTHER))
    shelf_round(policy, Frame(p, q))
    # the policy's track of A is where A is reported, not where the headline fit puts the pattern
    assert (policy.tracks["A"].x, policy.tracks["A"].y) == (10.0, 20.0)
