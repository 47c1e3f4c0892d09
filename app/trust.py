"""Whether a pose is precise enough to be acted on: the `uncertain` status (SPEC §11 `uncertainty`).

A pose whose 95 % position bound exceeds the configured limit keeps its P and R (a person or a
controller may still want them) but is marked `uncertain`, so that a controller that only picks `ok`
boxes refuses it. The next pose within the limit is `ok` again: nothing is latched. Pure: a pose in,
a pose out, tested without the service.
"""

from __future__ import annotations

from app.models import Pose


def gate(pose: Pose, max_xy_95: float | None) -> Pose:
    """`pose` marked `uncertain` when its `xy_95` exceeds `max_xy_95` (same units); unchanged when
    there is no limit, no bound, or the pose is not `ok` to begin with."""
    if max_xy_95 is None or pose.status != "ok" or pose.uncertainty is None:
        return pose
    xy = pose.uncertainty.xy_95
    if xy <= max_xy_95:
        return pose
    why = f"xy_95 {xy:.3g} {pose.units} exceeds the limit of {max_xy_95:g} {pose.units} (POSE__MAX_XY_95)"
    detail = why if pose.detail is None else f"{pose.detail}; {why}"
    return pose.model_copy(update={"status": "uncertain", "detail": detail})
