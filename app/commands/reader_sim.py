"""`rfid-pose reader-sim`: a simulated RFID reader on a pseudo-terminal or a TCP port.

The first stdout line is where to connect: the pty path (a stable symlink that survives simulated
unplugs), ``socket://HOST:PORT``, or for ``--protocol llrp`` (TCP only) ``tcp://HOST:PORT``.
With ``--control-port`` the second line is ``control socket://HOST:PORT``. Control commands come
one per line on stdin (unless --no-stdin) and/or on the control port; each gets one answer line
(``ok …`` / ``err why``) on the same channel. See `drivers.readers.simserver` (and
`drivers.readers.llrp.simulator` for LLRP) for the commands and faults. Stops on SIGINT/SIGTERM;
the end of stdin only ends the stdin channel, so the simulator can run with stdin at /dev/null.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys
import threading

from app.cli import CliError
from drivers.readers.llrp.simulator import LLRP_FAULTS, LlrpSimulator
from drivers.readers.simserver import FAULTS, ReaderSimulator


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = (
        "control commands: put EPC [ANT] [RSSI] [MISS] | remove EPC [ANT] | clear | fault KIND [COUNT] | "
        f"fault unplug [SECONDS] | list | status | help.  Faults: {', '.join(FAULTS)}; "
        f"llrp: {', '.join(LLRP_FAULTS)}."
    )
    parser.add_argument(
        "--protocol",
        choices=("r2000", "bri", "llrp"),
        required=True,
        help="wire protocol to speak (llrp: TCP only)",
    )
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="serve on a pseudo-terminal (prints its path)")
    where.add_argument("--tcp", type=int, metavar="PORT", help="serve on TCP PORT (0: any free port)")
    parser.add_argument(
        "--host", default="127.0.0.1", help="address for --tcp and --control-port (default %(default)s)"
    )
    parser.add_argument(
        "--link", metavar="PATH", help="path of the pty symlink (default: in a new temp directory)"
    )
    parser.add_argument(
        "--control-port", type=int, metavar="PORT", help="also take control commands on this TCP port"
    )
    parser.add_argument("--no-stdin", action="store_true", help="do not read control commands from stdin")
    parser.add_argument(
        "--tag",
        action="append",
        default=[],
        metavar="EPC[:ANT[:RSSI[:MISS]]]",
        help="a tag in the field at start (repeatable); antenna 1-based, RSSI dBm, miss probability 0..1",
    )
    parser.add_argument(
        "--antennas", default="1,2,3,4", help="antenna ports with a cable, 1-based (default %(default)s)"
    )
    parser.add_argument(
        "--address", type=lambda s: int(s, 0), default=1, help="R2000 reader address (default 1)"
    )
    parser.add_argument("--seed", type=int, help="seed for misses, noise and splits (reproducible runs)")
    parser.add_argument(
        "--unplug-downtime", type=float, default=0.5, metavar="S", help="seconds an unplug lasts"
    )
    parser.add_argument(
        "--reply-delay", type=float, default=0.0, metavar="S", help="seconds before each reply starts"
    )
    parser.add_argument(
        "--round",
        type=float,
        default=0.05,
        metavar="S",
        help="llrp: seconds between the inventory rounds a started ROSpec reports (default %(default)s)",
    )


def run(args: argparse.Namespace) -> int:
    try:
        antennas = tuple(int(a) for a in args.antennas.split(",") if a.strip())
    except ValueError:
        raise CliError(
            f"--antennas must be a comma-separated list of numbers, got {args.antennas!r}"
        ) from None
    sim: ReaderSimulator
    if args.protocol == "llrp":
        if args.pty:
            raise CliError("LLRP runs over TCP only: use --tcp PORT (5084 is LLRP's port) instead of --pty")
        if args.round <= 0:
            raise CliError(f"--round must be > 0 seconds, got {args.round}")
        sim = LlrpSimulator(
            antennas=antennas, seed=args.seed, unplug_downtime_s=args.unplug_downtime, round_s=args.round
        )
    else:
        sim = ReaderSimulator(
            args.protocol,
            address=args.address,
            antennas=antennas,
            seed=args.seed,
            unplug_downtime_s=args.unplug_downtime,
            reply_delay_s=args.reply_delay,
        )
    for spec in args.tag:
        parts = spec.split(":")
        try:
            sim.field.put(
                parts[0],
                int(parts[1]) if len(parts) > 1 else 1,
                float(parts[2]) if len(parts) > 2 else -50.0,
                float(parts[3]) if len(parts) > 3 else 0.0,
            )
        except (ValueError, IndexError) as exc:
            raise CliError(f"bad --tag {spec!r}: {exc}") from None
    return asyncio.run(_serve(sim, args))


async def _serve(sim: ReaderSimulator, args: argparse.Namespace) -> int:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        try:
            where = await sim.start_pty(args.link) if args.pty else await sim.start_tcp(args.host, args.tcp)
        except OSError as exc:
            raise CliError(f"cannot serve: {exc}") from None
        print(where, flush=True)
        if args.control_port is not None:
            try:
                host, port = await sim.start_control(args.host, args.control_port)
            except OSError as exc:
                raise CliError(f"cannot serve the control port: {exc}") from None
            print(f"control socket://{host}:{port}", flush=True)
        lines: asyncio.Queue[str | None] = asyncio.Queue()
        if not args.no_stdin:
            # A thread, because stdin may be a file or /dev/null, which asyncio pipes refuse.
            threading.Thread(target=_read_stdin, args=(loop, lines), daemon=True, name="stdin").start()
        stopper = asyncio.create_task(stop.wait())
        while True:
            getter = asyncio.create_task(lines.get())
            done, _ = await asyncio.wait({getter, stopper}, return_when=asyncio.FIRST_COMPLETED)
            if stopper in done:
                getter.cancel()
                break
            line = getter.result()
            if line is None:  # stdin ended: keep serving until a signal
                await stopper
                break
            if line.strip():
                print(sim.handle_control(line), flush=True)
        return 0
    finally:
        await sim.stop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError, RuntimeError):
                loop.remove_signal_handler(sig)


def _read_stdin(loop: asyncio.AbstractEventLoop, lines: asyncio.Queue[str | None]) -> None:
    try:
        for line in sys.stdin:
            loop.call_soon_threadsafe(lines.put_nowait, line)
    finally:
        with contextlib.suppress(RuntimeError):  # the loop may be closed already at exit
            loop.call_soon_threadsafe(lines.put_nowait, None)
