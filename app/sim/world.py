"""The simulated shelf of the demo: boxes that arrive, move, flip and leave.

One `World` drives both halves of the simulation, so they always agree: the reader simulator's
`TagField` (which tags the simulated reader reads, on which antenna) and the synthetic camera's scene
(which boxes it renders, where). Every change goes through one lock and bumps `version`; the scene
changes before the tag appears and the tag goes before the box, so the reader never reports a box the
camera cannot see yet.

A *scene file* (JSON) holds a static world, so that separate processes — `rfid-pose reader-sim
--tag ...` and `rfid-pose serve` with `RFID_POSE_CAMERA__SOURCE=synthetic:<scene.json>` — can share it:

    {"boxes": [{"epc": "354A57182C246FFFFFFFFFFF", "length": 254, "width": 127, "height": 50.8,
                "unit": "mm", "side_up": 1, "phi_deg": 30, "x": 203, "y": 152, "antenna": 1}]}

Units are mm on the shelf (x, y; the thesis bench is about 406 x 305 mm); box edges may be in any
PML unit and are converted.

`ShelfScript` is the demo's choreography (`rfid-pose demo`): a shelf of kraft cartons with tape and
labels on three antennas, whose arrivals, moves, stack and departures exercise every rule of the
shelf policy (SPEC §12, docs/service.md). `DemoScript` is the older one-box-at-a-time choreography
(random places, moves, flips), used when the PML directory lacks the shelf's boxes.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import random
import threading
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from app.pose.dims import Dims

log = logging.getLogger(__name__)

SHELF_MM = (406.0, 305.0)  # the thesis bench, the default synthetic camera's view


@dataclass(frozen=True)
class WorldBox:
    epc: str
    dims: Dims  # mm
    side_up: int = 1
    phi_deg: float = 0.0
    x: float = SHELF_MM[0] / 2
    y: float = SHELF_MM[1] / 2
    antenna: int = 1
    rssi_dbm: float = -50.0
    miss_probability: float = 0.0
    name: str = ""
    support: float = 0.0  # mm: Z of the face it rests on (the top of the box below it in a stack)
    cardboard: float | None = None  # kraft faces of this grey (0..1), with tape and a label; None: black

    def placement(self) -> Any:
        from app.sim.render import BoxPlacement

        return BoxPlacement(
            self.dims,
            self.side_up,
            self.phi_deg,
            self.x,
            self.y,
            self.epc,
            support=self.support,
            cardboard=self.cardboard,
        )

    def top(self) -> float:
        """Z of its up face: where a box stacked on it rests."""
        from app.pose.pattern import up_height

        return self.support + up_height(self.dims, self.side_up)

    def to_json(self) -> dict[str, Any]:
        return {
            "epc": self.epc,
            "length": self.dims.length,
            "width": self.dims.width,
            "height": self.dims.height,
            "unit": "mm",
            "side_up": self.side_up,
            "phi_deg": self.phi_deg,
            "x": self.x,
            "y": self.y,
            "antenna": self.antenna,
            "rssi_dbm": self.rssi_dbm,
            "miss_probability": self.miss_probability,
            "name": self.name,
            "support": self.support,
            "cardboard": self.cardboard,
        }


_BOX_KEYS = {
    "epc",
    "length",
    "width",
    "height",
    "unit",
    "side_up",
    "phi_deg",
    "x",
    "y",
    "antenna",
    "rssi_dbm",
    "miss_probability",
    "name",
    "support",
    "cardboard",
}


def box_from_json(doc: Any) -> WorldBox:
    """One box of a scene file (or of pml_store/boxes.json, placed at the centre); ValueError says why."""
    if not isinstance(doc, dict):
        raise ValueError("a box must be a JSON object")
    unknown = set(doc) - _BOX_KEYS
    if unknown:
        raise ValueError(f"unknown box keys {sorted(unknown)}; known: {sorted(_BOX_KEYS)}")
    from app.epc import normalize_epc

    try:
        dims = Dims.sorted(float(doc["length"]), float(doc["width"]), float(doc["height"]))
        dims = dims.converted(str(doc.get("unit", "mm")), "mm")
        side = int(doc.get("side_up", 1))
        if not 1 <= side <= 6:
            raise ValueError(f"side_up must be 1..6, got {side}")
        return WorldBox(
            epc=normalize_epc(str(doc["epc"])),
            dims=dims,
            side_up=side,
            phi_deg=float(doc.get("phi_deg", 0.0)),
            x=float(doc.get("x", SHELF_MM[0] / 2)),
            y=float(doc.get("y", SHELF_MM[1] / 2)),
            antenna=int(doc.get("antenna", 1)),
            rssi_dbm=float(doc.get("rssi_dbm", -50.0)),
            miss_probability=float(doc.get("miss_probability", 0.0)),
            name=str(doc.get("name", "")),
            support=float(doc.get("support", 0.0)),
            cardboard=None if doc.get("cardboard") is None else float(doc["cardboard"]),
        )
    except KeyError as exc:
        raise ValueError(f"box is missing {exc.args[0]!r}") from None


def load_scene(path: Path) -> list[WorldBox]:
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"cannot read scene {path}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"scene {path} is not JSON: {exc.msg} at line {exc.lineno}") from None
    boxes = doc.get("boxes") if isinstance(doc, dict) else doc
    if not isinstance(boxes, list):
        raise ValueError(f'scene {path} must be {{"boxes": [...]}}')
    try:
        return [box_from_json(b) for b in boxes]
    except ValueError as exc:
        raise ValueError(f"scene {path}: {exc}") from None


def save_scene(path: Path, boxes: Sequence[WorldBox]) -> None:
    Path(path).write_text(json.dumps({"boxes": [b.to_json() for b in boxes]}, indent=2), encoding="utf-8")


class World:
    """Boxes on the shelf, mirrored into a reader simulator's TagField when one is given. Thread-safe."""

    def __init__(self, field: Any | None = None, boxes: Sequence[WorldBox] = ()) -> None:
        self.field = field
        self._lock = threading.Lock()
        self._boxes: dict[str, WorldBox] = {}
        self._tagged: set[str] = set()
        self.version = 0
        for box in boxes:
            self.put(box)

    @classmethod
    def from_scene_file(cls, path: Path, field: Any | None = None) -> World:
        return cls(field, load_scene(path))

    def put(self, box: WorldBox, *, tag: bool = True) -> None:
        """Place or replace a box; with `tag`, its tag enters the field after the box is in view."""
        with self._lock:
            self._boxes[box.epc] = box
            self.version += 1
            if tag:
                self._tag_in(box)

    def _tag_in(self, box: WorldBox) -> None:
        if self.field is not None:
            self.field.put(box.epc, box.antenna, box.rssi_dbm, box.miss_probability)
        self._tagged.add(box.epc)

    def move(self, epc: str, **changes: Any) -> WorldBox:
        """Change some of x, y, phi_deg, side_up (a flip) of a box on the shelf."""
        with self._lock:
            box = replace(self._boxes[epc], **changes)
            self._boxes[epc] = box
            self.version += 1
            return box

    def remove_tag(self, epc: str) -> None:
        """The tag stops answering (the box is being carried off); the box is still in view."""
        with self._lock:
            if self.field is not None:
                self.field.remove(epc)
            self._tagged.discard(epc)

    def remove(self, epc: str) -> None:
        """The box leaves: its tag first, then the box."""
        with self._lock:
            if self.field is not None:
                self.field.remove(epc)
            self._tagged.discard(epc)
            if self._boxes.pop(epc, None) is not None:
                self.version += 1

    def clear(self) -> None:
        with self._lock:
            if self.field is not None:
                for epc in self._tagged:
                    self.field.remove(epc)
            self._tagged.clear()
            self._boxes.clear()
            self.version += 1

    def boxes(self) -> list[WorldBox]:
        with self._lock:
            return list(self._boxes.values())

    def snapshot(self) -> tuple[int, list[Any]]:
        """(version, placements) taken together, for the renderer."""
        with self._lock:
            return self.version, [b.placement() for b in self._boxes.values()]


class SceneFileWorld(World):
    """A World that follows its scene file: when the file changes (another process rewrote it, best
    with an atomic rename), the next snapshot holds the new boxes. A file that does not parse keeps
    the boxes it had, with one warning per change, so a half-written file never empties the shelf."""

    def __init__(self, path: Path, field: Any | None = None) -> None:
        self.path = Path(path)
        self._stamp = self._stat()
        super().__init__(field, load_scene(self.path))

    def _stat(self) -> tuple[int, int, int] | None:
        try:
            st = self.path.stat()
        except OSError:
            return None
        return (st.st_mtime_ns, st.st_ino, st.st_size)

    def _follow(self) -> None:
        stamp = self._stat()
        if stamp == self._stamp or stamp is None:
            return
        self._stamp = stamp
        try:
            boxes = load_scene(self.path)
        except ValueError as exc:
            log.warning("scene file changed but cannot be used (keeping the last scene): %s", exc)
            return
        with self._lock:
            self._boxes = {b.epc: b for b in boxes}
            self.version += 1
        log.info("scene %s: %d box(es)", self.path, len(boxes))

    def snapshot(self) -> tuple[int, list[Any]]:
        self._follow()
        return super().snapshot()

    def boxes(self) -> list[WorldBox]:
        self._follow()
        return super().boxes()


def footprint_radius(box: WorldBox) -> float:
    """Half the diagonal of the face the box rests on: its reach from the centre at any angle."""
    from app.pose.pattern import face_size

    a, b = face_size(box.dims, box.side_up)
    return 0.5 * math.hypot(a, b)


def random_spot(box: WorldBox, rng: random.Random, *, margin: float = 10.0) -> tuple[float, float]:
    """A centre that keeps the whole box on the shelf (or the shelf's centre when it cannot)."""
    r = footprint_radius(box) + margin
    xs = (r, SHELF_MM[0] - r)
    ys = (r, SHELF_MM[1] - r)
    x = rng.uniform(*xs) if xs[0] < xs[1] else SHELF_MM[0] / 2
    y = rng.uniform(*ys) if ys[0] < ys[1] else SHELF_MM[1] / 2
    return x, y


def catalogue_from_boxes_json(path: Path) -> list[WorldBox]:
    """pml_store/boxes.json ([{epc, length, width, height, unit, name}]) as boxes at the shelf centre."""
    doc = json.loads(Path(path).read_text(encoding="utf-8"))
    if not isinstance(doc, list):
        raise ValueError(f"{path} must be a JSON list of boxes")
    return [box_from_json(b) for b in doc]


class DemoScript:
    """The demo's shelf life. `linger_s` keeps a leaving box in view after its tag went silent, longer
    than the presence lost timeout, so its last pose is of the box and not of an empty shelf."""

    def __init__(
        self,
        world: World,
        catalogue: Sequence[WorldBox],
        *,
        seed: int | None = None,
        step_s: float = 3.0,
        linger_s: float = 3.0,
        pair_every: int = 4,
    ) -> None:
        if not catalogue:
            raise ValueError("the demo needs at least one box")
        self.world = world
        self.catalogue = list(catalogue)
        self.rng = random.Random(seed)
        self.step_s = step_s
        self.linger_s = linger_s
        self.pair_every = pair_every

    def _place(self, box: WorldBox, side: int | None = None) -> WorldBox:
        side = side if side is not None else self.rng.choice([1, 2, 3, 4, 5, 6])
        box = replace(box, side_up=side, phi_deg=round(self.rng.uniform(0, 360), 1))
        x, y = random_spot(box, self.rng)
        return replace(box, x=round(x, 1), y=round(y, 1))

    def _place_apart(self, base: WorldBox, other: WorldBox) -> WorldBox:
        """Placed flat where it does not overlap `other` (best of a few tries on a small shelf)."""
        best, best_gap = self._place(base, side=1), -math.inf
        for _ in range(30):
            cand = self._place(base, side=1)
            gap = (
                math.hypot(cand.x - other.x, cand.y - other.y)
                - footprint_radius(cand)
                - footprint_radius(other)
            )
            if gap > best_gap:
                best, best_gap = cand, gap
            if gap > 0:
                break
        return best

    @staticmethod
    def _say(what: str, box: WorldBox) -> None:
        log.info(
            "world: %s %s (%s) side %d up, reading toward %.1f°, at (%.1f, %.1f) mm",
            what,
            box.epc,
            box.name or f"{box.dims.length:g}x{box.dims.width:g}x{box.dims.height:g} mm",
            box.side_up,
            box.phi_deg,
            box.x,
            box.y,
        )

    async def _leave(self, box: WorldBox) -> None:
        log.info("world: %s leaves (tag silent now, box out of view in %.1f s)", box.epc, self.linger_s)
        self.world.remove_tag(box.epc)
        await asyncio.sleep(self.linger_s)
        self.world.remove(box.epc)

    async def run(self) -> None:
        """Forever (until cancelled): one episode per box of the catalogue, in turn."""
        episode = 0
        while True:
            for base in self.catalogue:
                episode += 1
                await self.episode(base, with_second=self.pair_every > 0 and episode % self.pair_every == 0)

    async def episode(self, base: WorldBox, *, with_second: bool = False) -> None:
        step = self.step_s
        box = self._place(base, side=self.rng.choice([1, 2]))  # arrive lying flat, like a box put down
        self._say("arrives:", box)
        self.world.put(box)
        await asyncio.sleep(step)
        x, y = random_spot(box, self.rng)
        box = self.world.move(
            box.epc, x=round(x, 1), y=round(y, 1), phi_deg=round(self.rng.uniform(0, 360), 1)
        )
        self._say("moved:", box)
        await asyncio.sleep(step)
        flipped = self._place(box, side=self.rng.choice([s for s in range(1, 7) if s != box.side_up]))
        box = self.world.move(
            box.epc, side_up=flipped.side_up, x=flipped.x, y=flipped.y, phi_deg=flipped.phi_deg
        )
        self._say("flipped:", box)
        await asyncio.sleep(step)
        if with_second:
            others = [b for b in self.catalogue if b.epc != box.epc]
            if others:
                second = self._place_apart(self.rng.choice(others), box)
                self._say("a second box joins:", second)
                self.world.put(second)
                await asyncio.sleep(step)
                await self._leave(second)
                await asyncio.sleep(step)
        await self._leave(box)
        await asyncio.sleep(step / 2)


# --- the shelf demo ---------------------------------------------------------------------------------

# The demo's boxes (pml_store/): three cartons of one SKU, a large carton, a tray, a small box that is
# stacked on the large carton.
SKU_A = ("3034257BF7194E400000303A", "3034257BF7194E400000303B", "3034257BF7194E400000303C")
CARTON = "3034257BF7194E4000003039"
TRAY = "3034257BF7194E8000000001"
STACKED = "350000001000001000000001"
SHELF_EPCS = (*SKU_A, CARTON, TRAY, STACKED)

# Antenna zones of the demo (mm on the shelf): antenna 1 reads the left half, antenna 2 the right
# half, antenna 3 (the door) reads the whole shelf and has no zone.
DEMO_ZONES: dict[int, list[list[tuple[float, float]]]] = {
    1: [[(0.0, 0.0), (203.0, 0.0), (203.0, SHELF_MM[1]), (0.0, SHELF_MM[1])]],
    2: [[(203.0, 0.0), (SHELF_MM[0], 0.0), (SHELF_MM[0], SHELF_MM[1]), (203.0, SHELF_MM[1])]],
}
DEMO_ANTENNAS = (1, 2, 3)

# Kraft cardboard over the shelf's grey (DEMO_SHELF_GREY) up to well over half-way to the paper's white:
# rendered faces at grey 103-164, the range of real kraft cartons (SPEC §3), so the demo needs the pose
# core's local contrast (a frame-wide threshold would fall between the cardboard and the shelf).
DEMO_SHELF_GREY = 90.0
CARDBOARD_LEVELS = (0.1, 0.35, 0.55, 0.2, 0.45, 0.3)


class ShelfScript:
    """The shelf demo's choreography, one act per `step_s`, forever (see the module's docstring).

    Each act is logged with the rule of the shelf policy it shows. A leaving box's tag goes silent
    first and the box stays in view for `linger_s` (longer than the lost timeout), as when it is
    being picked up: its departed track keeps its pattern from being given to a box of its size."""

    def __init__(
        self, world: World, catalogue: Sequence[WorldBox], *, step_s: float = 3.0, linger_s: float = 3.0
    ):
        by_epc = {b.epc: b for b in catalogue}
        missing = [e for e in SHELF_EPCS if e not in by_epc]
        if missing:
            raise ValueError(f"the shelf demo needs the boxes {', '.join(missing)} in boxes.json")
        self.world = world
        self.step_s = step_s
        self.linger_s = linger_s
        shade = iter(CARDBOARD_LEVELS * 2)

        def box(epc: str, x: float, y: float, phi: float, antenna: int, side: int = 1, **kw: Any) -> WorldBox:
            return replace(
                by_epc[epc], x=x, y=y, phi_deg=phi, side_up=side, antenna=antenna, cardboard=next(shade), **kw
            )

        a1, a2, a3 = SKU_A
        carton = box(CARTON, 330.0, 80.0, 90.0, 2)
        self.boxes = {
            "A1": box(a1, 75.0, 60.0, 0.0, 1),
            "A2": box(a2, 75.0, 160.0, 180.0, 1, side=2),
            "A3": box(a3, 215.0, 90.0, 90.0, 3),
            "carton": carton,
            "tray": box(TRAY, 335.0, 240.0, 0.0, 2),
            "stacked": box(STACKED, 330.0, 80.0, 75.0, 2, support=carton.top()),
        }

    async def _act(self, what: str) -> None:
        log.info("shelf: %s", what)
        await asyncio.sleep(self.step_s)

    def _put(self, name: str, **changes: Any) -> WorldBox:
        b = replace(self.boxes[name], **changes)
        self.world.put(b)
        return b

    async def _leave(self, *names: str) -> None:
        for n in names:
            self.world.remove_tag(self.boxes[n].epc)
        await asyncio.sleep(self.linger_s)
        for n in names:
            self.world.remove(self.boxes[n].epc)

    async def run(self) -> None:
        while True:
            await self.once()

    async def once(self) -> None:
        """One pass of the shelf's life; the shelf is empty again at the end."""
        b = self.boxes
        self._put("A1")
        await self._act("A1 (SKU A) arrives on antenna 1: one box, one pattern of its size -> dimensions")
        self._put("A2")
        await self._act(
            "A2 (SKU A too) arrives: A1 keeps its pattern (continuity), A2 takes the new one (arrival)"
        )
        self._put("carton")
        self._put("tray")
        await self._act("a carton and a tray arrive on antenna 2: other sizes -> dimensions")
        self.world.move(b["A2"].epc, x=75.0, y=255.0, phi_deg=150.0)
        await self._act("A2 slides to the back while present: it keeps its EPC (moved)")
        self._put("stacked")
        await self._act(
            "a small box is stacked on the carton: the carton's pattern is covered -> not_in_view"
        )
        await self._leave("A1")
        await self._act("A1 leaves (tag silent, then the box): its track goes with it, A2 stays A2")
        self._put("A1", antenna=3)
        self._put("A3")
        await self._act(
            "A1 and A3 (SKU A) arrive together on antenna 3 (no zone): both ambiguous, 2 candidates"
        )
        await self._leave("A3")
        await self._act("A3 leaves: A1 is the one left (resolved)")
        await self._leave("stacked")
        await self._act("the small box is taken off: the carton's pattern is in view again")
        await self._leave("A1")
        self._put("A1", antenna=1, y=160.0, phi_deg=30.0)  # where A2 was: not where A1's track was
        self._put("A3", antenna=2)
        await self._act(
            "A1 (antenna 1, left zone) and A3 (antenna 2, right zone) arrive together: zones decide"
        )
        for name in ("A1", "A3", "A2", "tray", "carton"):
            await self._leave(name)
        await self._act("the shelf is empty; the departed boxes stay in the table")
