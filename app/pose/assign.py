"""Which posed pattern belongs to which given box, by dimensions alone (SPEC §12, cue 1).

Pure: detections (each with the boxes it may be the up face of, `Detection.fits`) and the boxes in the
field go in, one decision per box comes out, in the boxes' order.

A pattern's size tells which boxes it may be, each at a feasible support; a better fit does not rule
out a worse one within the size's uncertainty. The base of a stack, its top covered, fits the top
box's pattern on the surface about as well as the top box fits it on the base: whichever box the
pattern is, the other shows none. So the frame's patterns are weighed together, as *readings*: each
pattern one box's up face at one of its fits (the pose core's `unlikely` ones included); each box
showing at most one pattern (boxes of equal dimensions: as many as there are of them); a box under a
stack showing none, so that a fit on a stack needs given boxes under it (one or two, whose heights
add up to its support) that show no pattern themselves; a fit at a measured height may stand on any
such stack within its tolerance, or on something not given. The readings allowed are those that give as
many patterns to boxes as any reading can, within READING_MARGIN of the likeliest (`fit_cost`; a box
neither seen nor under a stack costs what a box under a stack does). Then:

- a box is `ok` when exactly one pattern fits its dimensions (not `unlikely`), that pattern fits no
  box of other dimensions (likewise), it is the only box of those dimensions, and every allowed
  reading gives it that pattern;
- otherwise, when patterns fit it or an allowed reading gives it one, it is `ambiguous` with each of
  them as a candidate (boxes of equal dimensions get the same candidates): never a guess;
- a box with neither is `not_in_view` (patterns were read, none of its size) or `no_pattern` (no
  pattern was read at all).

The readings only ever take an `ok` away: a pattern that may be a box's only because every other box
it fits shows a pattern of its own stays ambiguous (it may be an untagged box's).

The service's shelf policy may resolve what is ambiguous here with its weaker cues (continuity,
arrival, antenna zones); this module is the first step it shares with `rfid-pose detect`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from datetime import datetime

from app.models import Pose
from app.pose.dims import Dims
from app.pose.estimate import DEPTH_PENALTY, SUPPORT_SIGMAS, Detection, Fit, split_direction
from app.pose.pattern import up_height
from app.pose.stacks import group_of, stack_tops

# Readings are enumerated pattern by pattern; past this many steps (dozens of boxes and patterns with
# many fits each: a hostile upload, never a shelf) every box a pattern fits is called ambiguous.
MAX_STEPS = 20_000
# Readings whose cost (`fit_cost`, summed) is within this of the likeliest reading's are allowed: the
# evidence does not tell them apart (up to e^1.5, 4.5 times less likely). On 600 shelf frames of
# bench_uncertainty (seeds 300000..300199 of each set, 2,103 visible up faces) 1.0, 1.5 and 2.0 all
# left no box `ok` at another box's pattern, with 962, 956 and 935 visible boxes `ok` (999 before):
# 1.0 had left one when a measured height was not yet weighed on the stacks near it (harsh frames,
# whose heights' sigmas run short), so this keeps half as much again.
READING_MARGIN = 1.5
# `possible_sizes` rules a pattern's likely fit to a box out by the boxes' number only where every
# other pattern that box likely fits fits it better by this much (`Fit.score`, about sigmas of the
# height). Over 3,000 shelves (1,000 each clean, harsh, raised on untagged trays, 640x480, seeds
# 4000000..), without it (and without sparing fits at measured heights) the policy posed one box at
# a false pattern on a harsh shelf and four more at other boxes' patterns on raised ones; with it,
# none beyond the 30 it posed wrong before (all on raised shelves), and 251 more boxes posed right.
RIVAL_MARGIN = 0.5
# A fit at a measured height (no feasible support within its tolerance, or two that tie under blur):
# the size puts it on something, given or not, as one box under it.
MEASURED_COST = DEPTH_PENALTY


@dataclass(frozen=True)
class Choice:
    """One pattern that may be the box's: the detection and the fit that puts this box there."""

    detection: Detection
    fit: Fit


@dataclass
class Assignment:
    """The decision for one box."""

    status: str  # "ok", "ambiguous", "not_in_view" or "no_pattern"
    choice: Choice | None = None  # status ok
    candidates: list[Choice] = field(default_factory=list)  # status ambiguous
    detail: str | None = None


def fit_cost(fit: Fit, side: int, dims: Dims, depth: int) -> float:
    """How unlikely a fit is, as a negative log-likelihood: half the squared distance in sigmas of the
    measured height from the support (a normal error), plus DEPTH_PENALTY per box under it; a fit at
    its measured height costs MEASURED_COST."""
    if fit.support_kind == "measured" or fit.z_measured is None or not fit.z_sigma:
        return MEASURED_COST
    return _height_cost(fit.z_measured - up_height(dims, side), fit.support, fit.z_sigma, depth)


def _height_cost(measured: float, support: float, sigma: float, depth: int) -> float:
    """Half the squared distance in sigmas of a measured support from a feasible one, plus
    DEPTH_PENALTY per box under it (`fit_cost`)."""
    gap = (measured - support) / sigma
    return 0.5 * gap * gap + DEPTH_PENALTY * depth


@dataclass(frozen=True)
class _Option:
    """One way a pattern may be a box's: its group, the fit, the boxes under it (group -> count)."""

    group: int
    choice: Choice
    under: dict[int, int]
    cost: float


@dataclass
class _Reading:
    count: int  # patterns given to boxes
    cost: float
    given: dict[int, tuple[int, ...]]  # group -> its patterns
    taken: dict[int, _Option]  # pattern -> how


def _options(
    detections: Sequence[Detection], dims_list: Sequence[Dims], groups: Sequence[int]
) -> list[list[_Option]]:
    """Per pattern, each way it may be a box's: one fit per group (its likeliest), a stack fit once
    per way the given boxes can make its support or another support within its tolerance."""
    out: list[list[_Option]] = []
    field = tuple(dims_list)
    for det in detections:
        seen: set[int] = set()
        opts: list[_Option] = []
        for fit in det.fits:
            if not 0 <= fit.dims_index < len(groups):
                continue
            g = groups[fit.dims_index]
            if g in seen:
                continue
            seen.add(g)
            dims = dims_list[fit.dims_index]
            choice = Choice(det, fit)
            if fit.support_kind == "stack":
                tops = stack_tops(field, fit.dims_index)
                for under in tops.at(fit.support):
                    opts.append(_Option(g, choice, under, fit_cost(fit, det.side, dims, sum(under.values()))))
                if fit.z_measured is not None and fit.z_sigma:
                    # The other stacks within the size's tolerance too: the pose core snapped to the
                    # likeliest height, but which boxes stand under it is the reading's to weigh. The
                    # likeliest may be made only of boxes that show patterns of their own, a stack a
                    # millimetre away of the box hidden under this one.
                    measured = fit.z_measured - up_height(dims, det.side)
                    tol = SUPPORT_SIGMAS * fit.z_sigma
                    for z, under in tops.between(measured - tol, measured + tol):
                        if abs(z - fit.support) > 1e-6 * max(1.0, z):
                            cost = _height_cost(measured, z, fit.z_sigma, sum(under.values()))
                            opts.append(_Option(g, choice, under, cost))
            elif fit.support_kind == "measured":
                # On something not given, or on one of the stacks within its tolerance (two of them
                # tie under blur, or its sigma runs short): the boxes under such a stack show nothing.
                opts.append(_Option(g, choice, {}, MEASURED_COST))
                if fit.z_sigma:
                    tol = SUPPORT_SIGMAS * fit.z_sigma
                    near = stack_tops(field, fit.dims_index).between(fit.support - tol, fit.support + tol)
                    for z, under in near:
                        cost = _height_cost(fit.support, z, fit.z_sigma, sum(under.values()))
                        opts.append(_Option(g, choice, under, cost))
            else:
                opts.append(_Option(g, choice, {}, fit_cost(fit, det.side, dims, 0)))
        out.append(sorted(opts, key=lambda o: o.cost))
    return out


@dataclass(frozen=True)
class _Way:
    """The options of one pattern that give it to one group by one fit, differing only in the boxes
    under it: their cost less DEPTH_PENALTY per box under (what the leaf gives back for each box a
    reading accounts for), cheapest first. Which of them a reading takes changes nothing but its cost
    and the boxes it needs, so the readings are walked a way at a time and the boxes under are chosen
    at each leaf (`_cheapest_piles`): a field of many boxes out of view (a reader's whole bay, a
    camera on part of it) lists a stack fit once per pile within its height's tolerance, hundreds of
    options, and walked an option at a time the readings were cut off at MAX_STEPS."""

    group: int
    piles: tuple[tuple[float, _Option], ...]

    @property
    def least(self) -> float:
        return self.piles[0][0]


def _ways(options: Sequence[_Option]) -> list[_Way]:
    """A pattern's options gathered by group and fit (`_Way`), the cheapest way first."""
    by: dict[tuple[int, int], list[tuple[float, _Option]]] = {}
    for o in options:
        net = o.cost - DEPTH_PENALTY * sum(o.under.values())
        by.setdefault((o.group, id(o.choice.fit)), []).append((net, o))
    ways = [_Way(g, tuple(sorted(piles, key=lambda p: p[0]))) for (g, _), piles in by.items()]
    return sorted(ways, key=lambda w: w.least)


def _cheapest_piles(
    ways: Sequence[_Way], used: dict[int, int], members: dict[int, int], steps: list[int]
) -> tuple[float, list[_Option]] | None:
    """The least cost (`_Way`) at which each way takes one of its piles, the boxes under them and
    the boxes already `used` within each group's number, and the options taken; None where no
    choice fits, or past MAX_STEPS (`steps`, shared with the readings' walk)."""
    rest = [0.0] * (len(ways) + 1)  # the least the ways from i on can cost
    for i in range(len(ways) - 1, -1, -1):
        rest[i] = rest[i + 1] + ways[i].least
    least = [math.inf]
    picked: list[list[_Option]] = []
    chosen: list[_Option] = []
    left = dict(used)

    def walk(i: int, cost: float) -> bool:
        steps[0] += 1
        if steps[0] > MAX_STEPS:
            return False
        if i == len(ways):
            if cost < least[0]:
                least[0] = cost
                picked[:] = [list(chosen)]
            return True
        for net, opt in ways[i].piles:
            if cost + net + rest[i + 1] >= least[0]:
                break  # cheapest first: none further on can do better
            if any(left[h] + n > members[h] for h, n in opt.under.items()):
                continue
            for h, n in opt.under.items():
                left[h] += n
            chosen.append(opt)
            ok = walk(i + 1, cost + net)
            chosen.pop()
            for h, n in opt.under.items():
                left[h] -= n
            if not ok:
                return False
        return True

    if not walk(0, 0.0) or not picked:
        return None
    return least[0], picked[0]


def _read(options: Sequence[Sequence[_Option]], members: dict[int, int]) -> list[_Reading] | None:
    """The readings the evidence allows (see the module docstring): of those that give as many
    patterns to boxes as any can, the ones within READING_MARGIN of the likeliest. A box that neither
    shows a pattern nor stands under a stack costs DEPTH_PENALTY: out of sight, as a box under another
    is; so a reading costs its options' costs less DEPTH_PENALTY per box they account for (`_Way`),
    plus DEPTH_PENALTY per box of the field not showing a pattern. None past MAX_STEPS."""
    boxes = sum(members.values())
    ways = [_ways(opts) for opts in options]
    shown = dict.fromkeys(members, 0)  # boxes of each group showing a pattern
    mine: dict[int, list[int]] = {g: [] for g in members}
    taken: dict[int, _Way] = {}
    leaves: list[_Reading] = []
    best = [-1, math.inf]  # the most patterns given to boxes in a reading so far, its least cost
    steps = [0]

    def walk(k: int, count: int, cost: float) -> bool:
        steps[0] += 1
        if steps[0] > MAX_STEPS:
            return False
        most = count + len(options) - k
        least = cost + DEPTH_PENALTY * (boxes - most)  # where it gives every pattern left a box
        if most < best[0] or (most == best[0] and least > best[1] + READING_MARGIN):
            return True  # costs only add up: this branch can do no better
        if k == len(options):
            piles = _cheapest_piles(list(taken.values()), shown, members, steps)
            if piles is None:
                return steps[0] <= MAX_STEPS  # no boxes left to stand under these patterns
            cost = piles[0] + DEPTH_PENALTY * (boxes - count)
            if count > best[0] or cost < best[1]:
                best[0], best[1] = count, min(cost, best[1]) if count == best[0] else cost
                # only the readings still allowed are kept
                leaves[:] = [r for r in leaves if r.count == count and r.cost <= best[1] + READING_MARGIN]
            if cost <= best[1] + READING_MARGIN:
                how = dict(zip(taken, piles[1], strict=True))
                leaves.append(_Reading(count, cost, {g: tuple(v) for g, v in mine.items()}, how))
            return True
        for way in ways[k]:
            if shown[way.group] + 1 > members[way.group]:
                continue
            shown[way.group] += 1
            mine[way.group].append(k)
            taken[k] = way
            ok = walk(k + 1, count + 1, cost + way.least)
            del taken[k]
            mine[way.group].pop()
            shown[way.group] -= 1
            if not ok:
                return False
        return walk(k + 1, count, cost)

    if not walk(0, 0, 0.0):
        return None
    return [r for r in leaves if r.count == best[0] and r.cost <= best[1] + READING_MARGIN]


def _groups(dims_list: Sequence[Dims]) -> tuple[list[int], dict[int, int]]:
    """Each box's group (boxes of equal dimensions, `group_of`) and how many boxes each group has."""
    groups = group_of(dims_list)
    members: dict[int, int] = {}
    for g in groups:
        members[g] = members.get(g, 0) + 1
    return groups, members


def assign_by_dimensions(detections: Sequence[Detection], dims_list: Sequence[Dims]) -> list[Assignment]:
    """One `Assignment` per box of `dims_list`, in order (see the module docstring). The detections'
    `fits` must index into `dims_list` (as `analyse_frame(image, calibration, dims_list)` makes them)."""
    groups, members = _groups(dims_list)
    options = _options(detections, dims_list, groups)
    # The patterns that fit each group about as well as any box (not `unlikely`), and the groups each
    # such pattern fits.
    fitting: dict[int, dict[int, Choice]] = {g: {} for g in members}
    likely_groups: list[set[int]] = []
    for k, opts in enumerate(options):
        likely = {o.group for o in opts if not o.choice.fit.unlikely}
        for o in opts:
            if o.group in likely:
                fitting[o.group].setdefault(k, o.choice)
        likely_groups.append(likely)
    readings = _read(options, members)
    out: list[Assignment] = []
    for i, dims in enumerate(dims_list):
        g = groups[i]
        size = f"{dims.length:g} x {dims.width:g} x {dims.height:g}"
        ways = {r.given[g] for r in readings} if readings is not None else {()}
        mine = dict(fitting[g])
        for r in readings or ():
            for k in r.given[g]:
                mine.setdefault(k, r.taken[k].choice)
        if not mine:
            if not detections:
                detail = f"no pattern read in the image (looked for a {size} box)"
                out.append(Assignment("no_pattern", detail=detail))
                continue
            detail = f"{len(detections)} pattern(s) read, none of a {size} box's size"
            out.append(
                Assignment(
                    "not_in_view",
                    detail=detail + " (occluded, outside the view, or its up face has no pattern)",
                )
            )
            continue
        if members[g] == 1 and len(mine) == 1:
            (k,) = mine
            if likely_groups[k] == {g} and ways == {(k,)}:
                out.append(Assignment("ok", choice=mine[k]))
                continue
        reasons = []
        if readings is None:
            reasons.append("too many patterns and boxes to weigh every reading")
        if members[g] > 1:
            reasons.append(f"{members[g]} boxes of {size} given")
        if len(mine) > 1:
            reasons.append(f"{len(mine)} patterns fit {size}")
        if any(len({o.group for o in options[k]}) > 1 for k in mine) or () in ways:
            reasons.append("a pattern fits other given boxes too (one hidden, under a stack or out of sight)")
        out.append(
            Assignment(
                "ambiguous",
                candidates=[mine[k] for k in sorted(mine)],
                detail="; ".join(reasons) + ": dimensions alone cannot tell which is which",
            )
        )
    return out


def as_detection(choice: Choice, dims: Dims) -> Detection:
    """The choice's detection with the fields of its chosen fit (the box's position, rotation, read
    direction and support): what `detection_to_pose` turns into a Pose."""
    det, fit = choice.detection, choice.fit
    theta, delta = split_direction(fit.phi_deg)
    quality = dict(det.quality)
    quality.update(fit.quality())
    assert fit.P is not None and fit.R is not None
    return replace(
        det,
        P=fit.P,
        R=fit.R,
        theta_deg=theta,
        delta_deg=delta,
        phi_deg=fit.phi_deg,
        dims=dims,
        dims_index=fit.dims_index,
        quality=quality,
        # the fit's own bounds where the pose core gave each fit its own (the pinhole method)
        uncertainty=fit.uncertainty if fit.uncertainty is not None else det.uncertainty,
        evidence=fit.evidence if fit.evidence is not None else det.evidence,
    )


def box_poses(
    detections: Sequence[Detection],
    boxes: Sequence[tuple[str | None, Dims]],
    *,
    units: str,
    captured_at: datetime | None,
    frame: int | None,
    present: bool = True,
    method: str | None = None,
    urn_of: Callable[[str], str | None] | None = None,
) -> list[Pose]:
    """One Pose per box (EPC or None, dimensions), in order, from the assignment by dimensions."""
    from app.pose.estimate import candidate_of, detection_to_pose, unposed

    dims_list = [d for _, d in boxes]
    out: list[Pose] = []
    for (epc, dims), a in zip(boxes, assign_by_dimensions(detections, dims_list), strict=True):
        urn = urn_of(epc) if (epc and urn_of) else None
        if a.status == "ok" and a.choice is not None:
            out.append(
                detection_to_pose(
                    as_detection(a.choice, dims),
                    epc=epc,
                    units=units,
                    captured_at=captured_at,
                    frame=frame,
                    present=present,
                    urn=urn,
                )
            )
            continue
        cands = [candidate_of(as_detection(c, dims)) for c in a.candidates] if a.candidates else None
        out.append(
            unposed(
                a.status,
                epc=epc,
                dims=dims,
                units=units,
                detail=a.detail,
                captured_at=captured_at,
                frame=frame,
                present=present,
                method=method,
                candidates=cands,
                urn=urn,
            )
        )
    return out


def boxes_of_sizes(sizes: Sequence[Dims], counts: Sequence[int]) -> tuple[list[Dims], list[int]]:
    """One entry per box, size `j` repeated `counts[j]` times in order, and each box's size: the boxes
    a frame is analysed for where boxes are counted by size (the service's shelf policy). The pose
    core needs each box: it looks for as many patterns of a size as there are boxes of it, and a
    stack of two boxes of one size is feasible only where two are given."""
    boxes: list[Dims] = []
    size_of_box: list[int] = []
    for j, (dims, n) in enumerate(zip(sizes, counts, strict=True)):
        boxes += [dims] * n
        size_of_box += [j] * n
    return boxes, size_of_box


def possible_sizes(
    detections: Sequence[Detection], boxes: Sequence[Dims], size_of_box: Sequence[int]
) -> list[set[int]]:
    """Per detection (of a frame analysed for `boxes`, as `boxes_of_sizes` lists them), the sizes
    (`size_of_box`) whose boxes it may be: each size some allowed reading gives it to, and each it
    fits (not `unlikely`) unless that would leave another pattern no box to be (`_leaves_one_out`).
    For the service's shelf policy, which groups its EPCs by size: a detection listed for two sizes
    is neither one's by dimensions alone (the covered base of a stack, say).

    `assign_by_dimensions`' candidates keep every likely fit, for `detect`: a pattern is a box's on
    dimensions alone only where no other box fits it. The policy's rules (elimination, continuity,
    zones) already take each pattern in view for a present box's; on that premise, a pattern that
    would be a tray's stacked on an A box only if the tray's own pattern, in view, were nobody's is
    an A box's, and the policy's cues may say which one. Only the boxes' number rules a fit out here,
    never its cost or the boxes under a stack: on raised shelves (bench_uncertainty `shelf-raised`)
    the true reading is often one the readings do not list (a box snapped to a stack that in truth
    stands on an untagged tray). And only where the patterns it would displace fit that box clearly
    better (`_ruled_out`): a false pattern breaks the premise."""
    groups, members = _groups(boxes)
    size_of_group = {g: size_of_box[b] for b, g in enumerate(groups)}
    options = _options(detections, boxes, groups)
    readings = _read(options, members)
    likely = [{o.group for o in opts if not o.choice.fit.unlikely} for opts in options]
    if readings is None:
        return [{size_of_group[g] for g in gs} for gs in likely]
    out: list[set[int]] = [set() for _ in detections]
    for r in readings:
        for g, taken in r.given.items():
            for k in taken:
                out[k].add(size_of_group[g])
    edges = [{o.group for o in opts} for opts in options]
    most = _most_matched(edges, members)
    # one fit per group (its options differ only in the boxes under it); a fit at a measured height
    # has no score to compare (on something not given, any height fits)
    score = [{o.group: _comparable_score(o.choice.fit) for o in opts} for opts in options]
    for k, gs in enumerate(likely):
        kept = {g for g in gs if not _ruled_out(k, g, likely, score, edges, members, most)}
        # Ruling out every likely fit would leave the pattern to the readings' unlikely ones alone,
        # which is no ground to rule anything out (a box's true fit may be the unlikely one).
        out[k] |= {size_of_group[g] for g in (kept or gs)}
    return out


def _most_matched(edges: Sequence[set[int]], capacity: dict[int, int]) -> int:
    """The most patterns that can be given to boxes at once, each pattern to one of its groups
    (`edges`), each group to at most its number of boxes: a bipartite matching, by augmenting
    paths (Kuhn); patterns and boxes number dozens at most."""
    owners: dict[int, list[int]] = {g: [] for g in capacity}

    def place(k: int, seen: set[int]) -> bool:
        for g in edges[k]:
            if g in seen or capacity.get(g, 0) <= 0:
                continue
            seen.add(g)
            if len(owners[g]) < capacity[g]:
                owners[g].append(k)
                return True
            for j in list(owners[g]):
                if place(j, seen):  # j moved to another group, freeing its place
                    owners[g].remove(j)
                    owners[g].append(k)
                    return True
        return False

    return sum(place(k, set()) for k in range(len(edges)))


def _comparable_score(fit: Fit) -> float:
    return math.inf if fit.support_kind == "measured" else fit.score


def _ruled_out(
    k: int,
    g: int,
    likely: Sequence[set[int]],
    score: Sequence[dict[int, float]],
    edges: Sequence[set[int]],
    members: dict[int, int],
    most: int,
) -> bool:
    """Whether pattern `k` is not group `g`'s: giving it to `g` leaves another pattern no box to be,
    and every other pattern `g` fits likely fits it better than `k` does by RIVAL_MARGIN (a false
    pattern, a label read as one, fits about as well as any: then `k` stays `g`'s too). Never a fit
    at a measured height, nor by one."""
    mine = score[k][g]
    rivals = [score[j][g] for j, gs in enumerate(likely) if j != k and g in gs]
    if math.isinf(mine) or not rivals or any(r > mine - RIVAL_MARGIN for r in rivals):
        return False
    return _leaves_one_out(edges, members, most, k, g)


def _leaves_one_out(edges: Sequence[set[int]], capacity: dict[int, int], most: int, k: int, g: int) -> bool:
    """Whether giving pattern `k` to group `g` leaves fewer patterns given to boxes than `most`."""
    rest = [set() if j == k else e for j, e in enumerate(edges)]
    return 1 + _most_matched(rest, {**capacity, g: capacity[g] - 1}) < most
