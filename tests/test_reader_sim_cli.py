"""`rfid-pose reader-sim` as a subprocess: the first line says where, stdin and TCP control it."""

from __future__ import annotations

import asyncio
import os
import signal
import sys

import pytest

from drivers.readers.registry import create_reader

EPC = "3034257BF7194E4000003039"

pytestmark = pytest.mark.timeout(60)


async def spawn(*args: str) -> asyncio.subprocess.Process:
    return await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "app",
        "reader-sim",
        *args,
        stdin=asyncio.subprocess.PIPE,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )


async def line(stream: asyncio.StreamReader) -> str:
    return (await asyncio.wait_for(stream.readline(), 30)).decode().strip()


async def ask(proc: asyncio.subprocess.Process, command: str) -> str:
    assert proc.stdin is not None and proc.stdout is not None
    proc.stdin.write(command.encode() + b"\n")
    await proc.stdin.drain()
    return await line(proc.stdout)


async def stop(proc: asyncio.subprocess.Process) -> int:
    if proc.returncode is None:
        proc.send_signal(signal.SIGTERM)
    return await asyncio.wait_for(proc.wait(), 30)


@pytest.mark.parametrize("protocol", ["r2000", "bri"])
async def test_pty_subprocess_controlled_on_stdin(protocol):
    proc = await spawn("--protocol", protocol, "--pty", "--seed", "1", "--tag", f"{EPC}:2:-47")
    try:
        assert proc.stdout is not None
        path = await line(proc.stdout)
        assert os.path.islink(path)  # noqa: ASYNC240 (a symlink lookup)
        assert await ask(proc, "list") == f"ok {EPC}:2:-47:0"
        async with create_reader(protocol, path, antennas=(1, 2), reply_timeout_s=5.0) as reader:
            reads = await reader.inventory()
            assert [(r.epc, r.antenna) for r in reads] == [(EPC, 2)]
            assert await ask(proc, "put 3034257BF7194E4000003040 1") == "ok 3034257BF7194E4000003040 1"
            assert len(await reader.inventory()) == 2
            assert await ask(proc, "fault garbage") == "ok"
            assert len(await reader.inventory()) == 2
            assert reader.status().errors.get("garbage", 0) >= 1
            assert (await ask(proc, "fault bogus")).startswith("err")
            assert await ask(proc, "clear") == "ok"
            assert await reader.inventory() == []
    finally:
        rc = await stop(proc)
    assert rc == 0
    assert not os.path.lexists(path)  # noqa: ASYNC240


async def test_tcp_subprocess_with_control_port():
    proc = await spawn("--protocol", "bri", "--tcp", "0", "--control-port", "0", "--no-stdin")
    try:
        assert proc.stdout is not None
        url = await line(proc.stdout)
        assert url.startswith("socket://127.0.0.1:")
        control = await line(proc.stdout)
        assert control.startswith("control socket://127.0.0.1:")
        host, port = control.removeprefix("control socket://").rsplit(":", 1)
        creader, cwriter = await asyncio.open_connection(host, int(port))
        cwriter.write(f"put {EPC} 1\n".encode())
        await cwriter.drain()
        assert (await line(creader)) == f"ok {EPC} 1"
        async with create_reader("bri", url, reply_timeout_s=5.0) as reader:
            assert [r.epc for r in await reader.inventory()] == [EPC]
        cwriter.close()
        await cwriter.wait_closed()
    finally:
        rc = await stop(proc)
    assert rc == 0


async def test_bad_arguments_are_one_line_errors():
    proc = await spawn("--protocol", "r2000", "--pty", "--tag", "NOTHEX")
    _, err = await asyncio.wait_for(proc.communicate(), 30)
    assert proc.returncode == 2
    assert err.decode().strip().splitlines()[-1].startswith("rfid-pose reader-sim: error: bad --tag")


async def test_llrp_subprocess_streams_reads_and_takes_faults_on_the_control_port():
    from drivers.readers.poller import ReaderPoller

    proc = await spawn(
        "--protocol", "llrp", "--tcp", "0", "--control-port", "0", "--no-stdin", "--tag", f"{EPC}:3:-52",
        "--round", "0.02",
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        url = await line(proc.stdout)
        assert url.startswith("tcp://127.0.0.1:")
        host, port = (await line(proc.stdout)).removeprefix("control socket://").rsplit(":", 1)
        creader, cwriter = await asyncio.open_connection(host, int(port))
        reader = create_reader("llrp", url, antennas="1,3", keepalive_s=0.5, reply_timeout_s=5.0)
        seen: list[tuple[str, int, float | None]] = []
        async with ReaderPoller(reader, backoff_initial_s=0.05, backoff_max_s=0.3) as poller:
            async for reads in poller:
                seen += [(r.epc, r.antenna, r.rssi_dbm) for r in reads]
                if seen:
                    break
            assert seen[0] == (EPC, 3, -52.0)
            cwriter.write(b"fault drop\n")
            await cwriter.drain()
            assert (await line(creader)) == "ok"
            async for _ in poller:
                if reader.status().reconnects >= 1:
                    break
            cwriter.write(b"status\n")
            await cwriter.drain()
            status = await line(creader)
            assert "rospecs_added=2" in status and "connections=2" in status, status
        cwriter.close()
        await cwriter.wait_closed()
    finally:
        rc = await stop(proc)
    assert rc == 0


async def test_llrp_on_a_pty_is_a_one_line_error():
    proc = await spawn("--protocol", "llrp", "--pty")
    _, err = await asyncio.wait_for(proc.communicate(), 30)
    assert proc.returncode == 2
    assert err.decode().strip().splitlines()[-1] == (
        "rfid-pose reader-sim: error: LLRP runs over TCP only: "
        "use --tcp PORT (5084 is LLRP's port) instead of --pty"
    )
