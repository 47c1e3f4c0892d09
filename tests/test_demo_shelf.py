"""The shelf demo's choreography through today's pose core and the shelf policy, in process: every act
is rendered (kraft cartons with tape and labels on the demo's shelf), analysed with the dimensions of
the EPCs in the field, and decided; the test checks that the demo shows every rule it claims to, and
that each pose is the right box's. Also the scene-file world the end-to-end tests use."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
from service_doubles import PML_STORE

from app.pose.estimate import analyse_frame
from app.shelf_policy import ShelfPolicy
from app.shelf_round import shelf_round
from app.sim.render import CameraModel, Photometry, render
from app.sim.world import (
    CARTON,
    DEMO_SHELF_GREY,
    DEMO_ZONES,
    SceneFileWorld,
    ShelfScript,
    World,
    WorldBox,
    catalogue_from_boxes_json,
    save_scene,
)

pytestmark = pytest.mark.timeout(120)


class Rounds:
    """What the service does per decision round (`Orchestrator._shelf_round`), without the service:
    presence from the World's tags, one frame analysed for each box, the readings' sizes, the
    policy."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.camera = CameraModel.thesis_bench(640, 480)
        self.calibration = self.camera.to_calibration()
        self.policy = ShelfPolicy(zones=DEMO_ZONES)
        self.present: set[str] = set()
        self.seen: list[tuple[str, str, str | None, int]] = []  # (act, epc, kind/rule, candidates)
        self.act = ""

    def run(self) -> None:
        boxes = {b.epc: b for b in self.world.boxes()}
        tagged = {e for e in boxes if e in self.world._tagged}
        for epc in sorted(self.present - tagged):
            self.policy.departed(epc)
        for epc in sorted(tagged - self.present):
            self.policy.arrived(epc, boxes[epc].antenna)
            self.policy.set_dims(epc, boxes[epc].dims)
        self.present = tagged
        if not self.policy.dims_list():
            return
        _, placements = self.world.snapshot()
        image = render(placements, self.camera, photometry=Photometry(black=DEMO_SHELF_GREY), seed=1).image
        search, detections, decisions = shelf_round(
            self.policy, lambda boxes: analyse_frame(image, self.calibration, boxes).detections
        )
        for epc, d in decisions.items():
            if d.kind == "pose":
                assert d.pattern is not None
                # as the service reports it: at the fit of the EPC's size
                p = search.detection_for(detections[d.pattern], boxes[epc].dims).P
                box = boxes[epc]
                assert np.hypot(p[0] - box.x, p[1] - box.y) < 1.0, (self.act, epc, d, p, box)
                self.seen.append((self.act, epc, d.rule, 0))
            else:
                self.seen.append((self.act, epc, d.kind, len(d.candidates)))


async def _play(rounds: Rounds, script: ShelfScript) -> None:
    async def act(what: str) -> None:
        rounds.act = what
        rounds.run()
        rounds.run()  # a re-pose: continuity

    async def leave(*names: str) -> None:
        for n in names:
            rounds.world.remove_tag(script.boxes[n].epc)
        rounds.run()  # tag silent, box still in view
        for n in names:
            rounds.world.remove(script.boxes[n].epc)
        rounds.run()

    script._act = act  # type: ignore[method-assign]
    script._leave = leave  # type: ignore[method-assign]
    await script.once()


def test_the_shelf_demo_shows_every_rule_on_cardboard():
    world = World()
    script = ShelfScript(world, catalogue_from_boxes_json(PML_STORE / "boxes.json"), step_s=0, linger_s=0)
    rounds = Rounds(world)
    asyncio.run(_play(rounds, script))
    outcomes = {what for _, _, what, _ in rounds.seen}
    assert {"dimensions", "continuity", "arrival", "moved", "zone", "ambiguous", "not_in_view"} <= outcomes
    a1, a2, a3 = (script.boxes[n].epc for n in ("A1", "A2", "A3"))
    by_act: dict[str, dict[str, tuple[str | None, int]]] = {}
    for act, epc, what, n in rounds.seen:  # the first decision of each EPC in each act
        by_act.setdefault(act, {}).setdefault(epc, (what, n))
    acts = list(by_act)
    second = next(a for a in acts if a.startswith("A2 (SKU A too)"))
    assert by_act[second][a1][0] == "continuity" and by_act[second][a2][0] in ("arrival", "continuity")
    moved = next(a for a in acts if a.startswith("A2 slides"))
    assert by_act[moved][a2][0] == "moved"
    stacked = next(a for a in acts if a.startswith("a small box is stacked"))
    assert by_act[stacked][CARTON][0] == "not_in_view"
    together = next(a for a in acts if "arrive together on antenna 3" in a)
    assert by_act[together][a1] == ("ambiguous", 2) and by_act[together][a3] == ("ambiguous", 2)
    zones = next(a for a in acts if "zones decide" in a)
    assert by_act[zones][a1][0] == by_act[zones][a3][0] == "zone"


def test_a_scene_file_world_follows_its_file(tmp_path: Path):
    path = tmp_path / "scene.json"
    dims = {b.epc: b.dims for b in catalogue_from_boxes_json(PML_STORE / "boxes.json")}
    one = WorldBox("3034257BF7194E400000303A", dims["3034257BF7194E400000303A"])
    save_scene(path, [one])
    world = SceneFileWorld(path)
    v1, placements = world.snapshot()
    assert [p.epc for p in placements] == [one.epc]
    two = WorldBox("3034257BF7194E400000303B", one.dims, x=80.0, support=60.0, cardboard=0.2)
    tmp = tmp_path / "next.json"
    save_scene(tmp, [one, two])
    tmp.replace(path)
    v2, placements = world.snapshot()
    assert v2 > v1 and [p.epc for p in placements] == [one.epc, two.epc]
    assert placements[1].support == 60.0 and placements[1].cardboard == 0.2
    path.write_text("{not json", encoding="utf-8")  # half-written: the last scene stays
    v3, placements = world.snapshot()
    assert v3 == v2 and len(placements) == 2


def test_the_demo_cartons_are_kraft_grey_100_to_170_on_the_rendered_frame():
    """SPEC §3 / issue 12: the demo's cardboard, as the camera sees it, spans the shades of real kraft
    cartons; measured on pixels: where a carton's faces differ from the same box rendered without
    cardboard (dark faces at the shelf's grey) is cardboard, tape or label, and its median is the shade."""
    world = World()
    script = ShelfScript(world, catalogue_from_boxes_json(PML_STORE / "boxes.json"), step_s=0, linger_s=0)
    camera = CameraModel.thesis_bench(640, 480)
    photometry = Photometry(black=DEMO_SHELF_GREY, noise_sigma=0.0)
    medians = []
    for box in script.boxes.values():
        bare = WorldBox(box.epc, box.dims, x=box.x, y=box.y, phi_deg=box.phi_deg, side_up=box.side_up)
        placed = WorldBox(
            box.epc, box.dims, x=box.x, y=box.y, phi_deg=box.phi_deg, side_up=box.side_up,
            cardboard=box.cardboard,
        )
        images = []
        for b in (bare, placed):
            w = World()
            w.put(b)
            _, placements = w.snapshot()
            images.append(render(placements, camera, photometry=photometry, seed=1).image[..., 1])
        changed = np.abs(images[1].astype(int) - images[0].astype(int)) > 8
        assert changed.sum() > 500, f"{box.epc}: no cardboard drawn"
        medians.append(float(np.median(images[1][changed])))
    assert all(100 <= m <= 170 for m in medians), medians
    assert max(medians) - min(medians) >= 40, medians  # light and dark cartons, not one shade


@pytest.mark.parametrize("silent", ["A1", "A2"])
def test_a_box_whose_tag_went_silent_keeps_its_pattern_from_the_present_box_of_its_size(silent):
    # Two cartons of SKU A, posed; one's tag goes silent while its box is still in view (being carried
    # off). The frame must be searched for both boxes (the present one and the ghost): searched for
    # the present one alone, the pose core stopped at the first pattern of the size, and when that
    # was the ghost's the dimensions rule gave it to the present EPC (`Rounds.run` checks every pose
    # against the box's place).
    world = World()
    script = ShelfScript(world, catalogue_from_boxes_json(PML_STORE / "boxes.json"), step_s=0, linger_s=0)
    rounds = Rounds(world)
    gone, stays = (script.boxes[n] for n in ((silent, "A2") if silent == "A1" else (silent, "A1")))
    for box in (gone, stays):
        world.put(box)
        rounds.run()
    world.remove_tag(gone.epc)
    rounds.seen.clear()
    rounds.run()
    assert rounds.policy.ghosts.keys() == {gone.epc}
    assert [(epc, what) for _, epc, what, _ in rounds.seen] == [(stays.epc, "continuity")]
