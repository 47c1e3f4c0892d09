"""The latest pose of every EPC seen, with waiters for `?fresh=true` and change notification.

Each pose is serialised to JSON once, when it is stored: `GET /pose/{epc}` and the websocket hub send
those bytes as they are, so a read costs a dictionary lookup, not a pydantic round trip. The store is
bounded: past `max_entries` the longest-departed EPCs are forgotten first (a warehouse sees boxes
pass for months; present ones are never evicted).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from app.models import Pose

log = logging.getLogger(__name__)

# Fields that change at every re-pose of a box that did not move; ignored when deciding "changed".
_VOLATILE = {"captured_at", "frame", "quality", "detail", "assigned_by"}


@dataclass(frozen=True, slots=True)
class StoredPose:
    pose: Pose
    json: bytes
    stored_at: float  # time.monotonic() when stored
    frame_monotonic: float | None  # exposure time of the frame it came from, if any


class PoseStore:
    def __init__(
        self, *, max_entries: int = 100_000, on_change: Callable[[StoredPose], None] | None = None
    ) -> None:
        self.max_entries = max_entries
        self._entries: OrderedDict[str, StoredPose] = OrderedDict()
        self._waiters: dict[str, list[tuple[float, asyncio.Future[StoredPose]]]] = {}
        self._on_change = on_change
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, epc: str) -> StoredPose | None:
        return self._entries.get(epc)

    def all(self) -> list[StoredPose]:
        return list(self._entries.values())

    def put(self, pose: Pose, *, frame_monotonic: float | None = None) -> StoredPose:
        """Store the newest pose of `pose.epc`; notifies on change and wakes fresh waiters it satisfies."""
        if pose.epc is None:
            raise ValueError("the store keys poses by EPC; this pose has none")
        epc = pose.epc
        previous = self._entries.get(epc)
        if frame_monotonic is None and previous is not None and pose.frame == previous.pose.frame:
            frame_monotonic = previous.frame_monotonic  # a status-only update keeps its frame's time
        stored = StoredPose(pose, pose.model_dump_json().encode(), time.monotonic(), frame_monotonic)
        self._entries[epc] = stored
        self._entries.move_to_end(epc)
        self._evict()
        self._wake(epc, stored)
        if self._on_change is not None and (previous is None or _changed(previous.pose, pose)):
            self._on_change(stored)
        return stored

    def update(self, epc: str, **fields: object) -> StoredPose | None:
        """Change some fields of the stored pose (e.g. `present`, `status`); None if never seen."""
        previous = self._entries.get(epc)
        if previous is None:
            return None
        return self.put(previous.pose.model_copy(update=fields), frame_monotonic=previous.frame_monotonic)

    def _evict(self) -> None:
        if len(self._entries) <= self.max_entries:
            return
        for epc in list(self._entries):
            if len(self._entries) <= self.max_entries:
                break
            if not self._entries[epc].pose.present and epc not in self._waiters:
                del self._entries[epc]
                self.evicted += 1

    def _wake(self, epc: str, stored: StoredPose) -> None:
        waiters = self._waiters.get(epc)
        if not waiters:
            return
        keep = []
        exposed = stored.frame_monotonic
        # A failure with no frame at all (PML down, camera down, ambiguous) also answers a waiter:
        # waiting longer would only run into the timeout with less information.
        failed_without_frame = stored.pose.frame is None and stored.pose.status not in ("ok", "pending")
        for after, fut in waiters:
            if fut.done():
                continue
            if (exposed is not None and exposed > after) or failed_without_frame:
                fut.set_result(stored)
            else:
                keep.append((after, fut))
        if keep:
            self._waiters[epc] = keep
        else:
            del self._waiters[epc]

    async def wait_fresh(self, epc: str, after: float, timeout_s: float) -> StoredPose:
        """The first pose of `epc` from a frame exposed after `after` (monotonic); raises TimeoutError."""
        current = self._entries.get(epc)
        if current is not None and current.frame_monotonic is not None and current.frame_monotonic > after:
            return current
        fut: asyncio.Future[StoredPose] = asyncio.get_running_loop().create_future()
        self._waiters.setdefault(epc, []).append((after, fut))
        try:
            async with asyncio.timeout(timeout_s):
                return await fut
        finally:
            waiters = self._waiters.get(epc)
            if waiters is not None:
                waiters[:] = [(a, f) for a, f in waiters if f is not fut]
                if not waiters:
                    del self._waiters[epc]

    def pending_waiters(self) -> int:
        return sum(len(w) for w in self._waiters.values())


def _changed(old: Pose, new: Pose) -> bool:
    return old.model_dump(exclude=_VOLATILE) != new.model_dump(exclude=_VOLATILE)
