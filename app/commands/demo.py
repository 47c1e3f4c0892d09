"""`rfid-pose demo`: the whole system on simulated hardware, in one command.

- a reader simulator speaking a real protocol (R2000, or `--protocol bri`) on a pseudo-terminal,
  read by the real driver through the pty, exactly as a USB reader would be; `--protocol llrp`
  runs the simulated LLRP network reader on a loopback TCP port instead;
- the PML store (`rfid-pose pml-store`) serving `pml_store/` over real HTTP on loopback, as a child
  process;
- the synthetic camera rendering the simulated shelf (`app.sim.world`), whose boxes arrive, move,
  flip and leave; the same World puts their tags into the simulator's field, so reader and camera
  agree;
- the service on http://127.0.0.1:8000 (`--port`), with every route of `rfid-pose serve`.

Ctrl-C (or SIGTERM) stops the service, the world, the simulator and the store, in that order.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import subprocess
import sys
from pathlib import Path
from typing import Any

from app.cli import CliError

log = logging.getLogger("app.demo")


def _default_store() -> Path:
    here = Path.cwd() / "pml_store"
    return here if here.is_dir() else Path(__file__).resolve().parents[2] / "pml_store"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--protocol", choices=("r2000", "bri", "llrp"), default="r2000", help="simulated protocol"
    )
    parser.add_argument("--host", default="127.0.0.1", help="address of the service (default %(default)s)")
    parser.add_argument("--port", type=int, default=8000, help="port of the service (default %(default)s)")
    parser.add_argument(
        "--insecure", action="store_true", help="listen on a non-loopback --host without RFID_POSE_API_TOKEN"
    )
    parser.add_argument("--pml-dir", type=Path, help="PML documents and boxes.json (default pml_store/)")
    parser.add_argument("--seed", type=int, default=None, help="seed of the world's choreography")
    parser.add_argument("--step", type=float, default=3.0, metavar="S", help="seconds between world events")
    parser.add_argument("--still", action="store_true", help="one box that stays put (no choreography)")


async def _start_store(directory: Path) -> tuple[asyncio.subprocess.Process, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "app", "pml-store", "--dir", str(directory), "--port", "0",
        stdout=subprocess.PIPE, stdin=subprocess.DEVNULL,
    )
    assert proc.stdout is not None
    try:
        async with asyncio.timeout(30):
            line = (await proc.stdout.readline()).decode().strip()
    except TimeoutError:
        line = ""
    if not line.startswith("http"):
        proc.kill()
        await proc.wait()
        raise CliError(f"the PML store did not start (first line: {line!r}); see the log above")
    return proc, line


async def _stop_store(proc: asyncio.subprocess.Process) -> None:
    if proc.returncode is None:
        proc.terminate()
        try:
            async with asyncio.timeout(5):
                await proc.wait()
        except TimeoutError:
            log.warning("PML store did not stop within 5 s: killing it")
            proc.kill()
            await proc.wait()


def quiet_libraries() -> None:
    """httpx logs every request at INFO; the health check asks the PML store every second."""
    logging.getLogger("httpx").setLevel(logging.WARNING)


async def _demo(args: argparse.Namespace) -> int:
    from app.commands.serve import bind, make_server, refuse_open_bind
    from app.service.app import create_app
    from app.settings import SettingsError, load_settings
    from app.sim.world import (
        DEMO_ANTENNAS,
        DEMO_ZONES,
        SHELF_EPCS,
        DemoScript,
        ShelfScript,
        World,
        catalogue_from_boxes_json,
    )
    from drivers.readers.llrp.simulator import LlrpSimulator
    from drivers.readers.simserver import ReaderSimulator

    directory = args.pml_dir or _default_store()
    boxes_json = directory / "boxes.json"
    if not boxes_json.is_file():
        raise CliError(f"{boxes_json} not found: give --pml-dir with PML files and a boxes.json")
    catalogue = catalogue_from_boxes_json(boxes_json)
    try:  # the same safe default as `serve`, checked before anything listens
        refuse_open_bind(load_settings(http={"host": args.host, "insecure": bool(args.insecure)}))
    except SettingsError as exc:
        raise CliError(str(exc)) from None
    sock = bind(args.host, args.port)

    sim: ReaderSimulator
    if args.protocol == "llrp":
        sim = LlrpSimulator(seed=args.seed)
        reader_url = await sim.start_tcp()
        log.info("reader simulator: LLRP network reader on %s", reader_url)
    else:
        sim = ReaderSimulator(args.protocol, seed=args.seed)
        reader_url = await sim.start_pty()
        log.info("reader simulator: %s protocol on pseudo-terminal %s (-> %s)", args.protocol.upper(),
                 reader_url, sim.pty_slave_path)
    store, store_url = await _start_store(directory)
    log.info("PML store: %s serving %s over HTTP (pid %d)", store_url, directory, store.pid)
    world = World(sim.field)
    shelf = not args.still and all(e in {b.epc for b in catalogue} for e in SHELF_EPCS)
    script_task: asyncio.Task[None] | None = None
    try:
        try:
            settings = load_settings(
                reader={"protocol": args.protocol, "url": reader_url, "antennas": list(DEMO_ANTENNAS)},
                pml={"url_template": store_url + "/{epc}.xml"},
                camera={"source": "synthetic"},
                http={"host": args.host, "port": sock.getsockname()[1], "insecure": bool(args.insecure)},
                pose={"zones": DEMO_ZONES if shelf else {}},
            )
        except SettingsError as exc:
            raise CliError(str(exc)) from None
        app = create_app(settings, parts=_demo_parts(world))
        server = make_server(app, settings)
        url = f"http://{args.host}:{sock.getsockname()[1]}"
        print(url, flush=True)

        async def choreography() -> None:
            while not server.started:  # noqa: ASYNC110 (uvicorn exposes only a flag)
                await asyncio.sleep(0.05)
            log.info("service: %s  (GET /poses, /pose/{epc}, /tags, websocket /ws/poses, docs at /docs)", url)
            if args.still:
                from dataclasses import replace

                box = replace(catalogue[0], phi_deg=30.0)
                log.info("world: %s stays on the shelf, side 1 up", box.epc)
                world.put(box)
                return
            if shelf:
                log.info("shelf: cartons arrive, move, stack, leave every %.1f s (antennas 1-3)", args.step)
                await ShelfScript(world, catalogue, step_s=args.step).run()
                return
            log.info("world: boxes from %s arrive, move, flip and leave every %.1f s", boxes_json, args.step)
            await DemoScript(world, catalogue, seed=args.seed, step_s=args.step).run()

        script_task = asyncio.create_task(choreography(), name="demo world")
        await server.serve(sockets=[sock])
    finally:
        if script_task is not None:
            script_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await script_task
        world.clear()
        await sim.stop()
        log.info("reader simulator stopped")
        await _stop_store(store)
        log.info("PML store stopped; demo over")
    return 0


def _demo_parts(world: Any) -> Any:
    """The synthetic camera over the demo's World, on a shelf lighter than the thesis' black one."""
    from app.service.app import Parts
    from app.sim.camera import SyntheticCamera
    from app.sim.render import CameraModel, Photometry
    from app.sim.world import DEMO_SHELF_GREY

    model = CameraModel.thesis_bench(640, 480)
    camera = SyntheticCamera(world, camera_model=model, photometry=Photometry(black=DEMO_SHELF_GREY))
    return Parts(world=world, camera=camera, camera_model=model)


def loop_factory() -> Any:
    """uvloop when installed (uvicorn[standard] brings it), as `serve` gets from uvicorn itself."""
    try:
        import uvloop
    except ImportError:
        return None
    return uvloop.new_event_loop


def run(args: argparse.Namespace) -> int:
    from app.commands.serve import exit_past_abandoned_work

    quiet_libraries()
    with asyncio.Runner(loop_factory=loop_factory()) as runner:
        status = runner.run(_demo(args))
    exit_past_abandoned_work()
    return status


