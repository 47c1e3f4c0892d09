"""One decision round of the shelf policy (SPEC §12) on one frame, without I/O.

The round is the same wherever it runs (the orchestrator, the demo's and the policy's tests,
benchmarks/bench_policy.py): the policy says which sizes are present and how many boxes of each may
be in view (ghosts included); the frame is searched for every one of those boxes; the frame's
readings give each pattern the sizes it may be; the policy decides. `ShelfSearch` holds what the
frame is searched for and is asked about, so that the orchestrator can run the two CPU-bound steps
in its pose workers and the rest in the event loop; `shelf_round` is the whole round for callers
that analyse frames themselves, synchronously.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from app.pose.assign import Choice, as_detection, boxes_of_sizes, possible_sizes
from app.pose.dims import Dims
from app.pose.estimate import Detection
from app.shelf_policy import Decision, ShelfPolicy, size_key


@dataclass(frozen=True)
class ShelfSearch:
    """What one round searches a frame for and asks the policy about."""

    dims_list: list[Dims]  # one entry per present size (`ShelfPolicy.dims_list`): what is decided
    boxes: list[Dims]  # one entry per box that may be in view: what the pose core looks for
    size_of_box: list[int]  # each box's size, an index into `dims_list`

    def possible_sizes(self, detections: Sequence[Detection]) -> list[set[int]]:
        """Per detection of a frame analysed for `boxes`, the sizes it may be by the frame's readings
        (`app.pose.assign.possible_sizes`): what `ShelfPolicy.decide` takes as `sizes`."""
        return possible_sizes(detections, self.boxes, self.size_of_box)

    def detection_for(self, detection: Detection, dims: Dims) -> Detection:
        """The detection as a box of `dims` (an EPC the policy gave it to, or may): the fields of its
        likeliest fit to that size. The policy may give a pattern to a size that is not its likeliest
        fit's (the readings rule that one out): its P, height and bounds are then that fit's, not the
        headline's, which stand the pattern at another box's height. The detection itself where it
        has no fit of that size."""
        key = size_key(dims)
        for fit in detection.fits:
            if size_key(self.boxes[fit.dims_index]) == key:
                return detection if fit is detection.fits[0] else as_detection(Choice(detection, fit), dims)
        return detection

    def view(self, detections: Sequence[Detection]) -> Callable[[int, Dims], Detection]:
        """`detection_for` on the frame's detections by index, each pattern and size worked out once:
        what `ShelfPolicy.decide` takes as `view`, so that its zones and tracks see each pattern where
        it is reported, and what the service reports."""
        seen: dict[tuple[int, tuple[float, float, float]], Detection] = {}

        def as_box(i: int, dims: Dims) -> Detection:
            key = (i, size_key(dims))
            if key not in seen:
                seen[key] = self.detection_for(detections[i], dims)
            return seen[key]

        return as_box


def shelf_search(policy: ShelfPolicy) -> ShelfSearch:
    """The search of the policy's next round: no boxes where no present EPC's dimensions are known."""
    dims_list = policy.dims_list()
    boxes, size_of_box = boxes_of_sizes(dims_list, policy.size_counts(dims_list))
    return ShelfSearch(dims_list, boxes, size_of_box)


def shelf_round(
    policy: ShelfPolicy, analyse: Callable[[list[Dims]], Sequence[Detection]]
) -> tuple[ShelfSearch, Sequence[Detection], dict[str, Decision]]:
    """One whole round: `analyse` poses a frame for the given boxes; returns the search, the frame's
    detections and the policy's decisions (the indices in them are the detections'; a pose to report
    for an EPC is `search.detection_for(detections[d.pattern], policy.dims(epc))`). The policy's
    tracks are updated."""
    search = shelf_search(policy)
    if not search.dims_list:
        return search, [], {}
    detections = analyse(search.boxes)
    sizes = search.possible_sizes(detections)
    return search, detections, policy.decide(search.dims_list, detections, sizes, search.view(detections))
