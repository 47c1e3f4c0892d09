"""PmlClient against real HTTP servers on 127.0.0.1: the store app under uvicorn and a raw server
that misbehaves on purpose (see tests/pml_servers.py). No timing assertions: only counts and kinds."""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from pml_servers import RawServer, StoreServer, free_port

from app.epc import InvalidEpc
from app.pml import KINDS, PmlClient, PmlError, format_pml

pytestmark = pytest.mark.timeout(30)

EPC = "3034257BF7194E4000003039"
OTHER = "354A57182C246FFFFFFFFFFF"


@pytest.fixture
def raw() -> Iterator[RawServer]:
    with RawServer() as server:
        yield server


@pytest.fixture
def store(tmp_path: Path) -> Iterator[StoreServer]:
    with StoreServer(tmp_path) as server:
        yield server


def client(template: str, **kw: object) -> PmlClient:
    options: dict[str, object] = {"connect_timeout_s": 1.0, "read_timeout_s": 1.0, "backoff_s": 0.01}
    options.update(kw)
    return PmlClient(template, **options)  # type: ignore[arg-type]


async def fails(c: PmlClient, epc: str, kind: str, fragment: str = "") -> PmlError:
    with pytest.raises(PmlError) as info:
        await c.get(epc)
    err = info.value
    assert err.kind == kind, err
    assert fragment in str(err), str(err)
    assert "\n" not in str(err) and str(err)
    assert err.epc == epc and err.url
    return err


# ---------------------------------------------------------------------------------------- happy path


async def test_fetch_from_the_store_server_then_cache_hit(store: StoreServer) -> None:
    store.write(EPC, dims=(76, 152, 102))
    async with client(store.template) as c:
        before = time.time()
        result = await c.get(EPC)
        assert not result.stale
        assert result.object.epc == EPC
        assert (result.object.dims.length, result.object.dims.width, result.object.dims.height) == (
            152,
            102,
            76,
        )
        assert result.source_url == f"{store.url}/{EPC}.xml"
        assert result.fetched_at >= before
        again = await c.get(EPC.lower())
        assert again.object == result.object
        stats = c.stats()
    assert store.served(EPC) == 1
    assert stats["misses"] == 1 and stats["hits"] == 1 and stats["requests"] == 1 and stats["entries"] == 1


async def test_url_has_the_normalised_epc(raw: RawServer) -> None:
    async with client(raw.template("ok")) as c:
        await c.get("urn:epc:id:sgtin:0614141.812345.12345")
        assert c.url_for(EPC.lower()) == f"{raw.url}/ok/{EPC}.xml"
    assert raw.count("ok", EPC) == 1


@pytest.mark.parametrize(
    "bad", ["../../etc/passwd", EPC + "/../x", EPC[:-1], "", EPC + "%2F", "urn:epc:id:gid:1.2.3"]
)
async def test_invalid_epc_never_reaches_a_url(raw: RawServer, bad: str) -> None:
    before = raw.total()
    async with client(raw.template("ok")) as c:
        with pytest.raises(InvalidEpc):
            await c.get(bad)
    assert raw.total() == before


# ------------------------------------------------------------------------------------ status codes


async def test_404_is_unknown_epc_and_not_retried(raw: RawServer, store: StoreServer) -> None:
    async with client(store.template) as c:
        await fails(c, EPC, "unknown_epc", f"no document for EPC {EPC} (HTTP 404)")
    for status in (404, 410):
        async with client(raw.template(f"status/{status}")) as c:
            err = await fails(c, EPC, "unknown_epc")
            assert err.status == status and err.http_status == 404
            assert c.stats()["errors_unknown_epc"] == 1
        assert raw.count(f"status/{status}", EPC) == 1


@pytest.mark.parametrize("status", [400, 401, 403, 418, 429])
async def test_other_4xx_are_bad_status_and_not_retried(raw: RawServer, status: int) -> None:
    async with client(raw.template(f"status/{status}"), retries=3) as c:
        err = await fails(c, EPC, "bad_status", f"HTTP {status}")
        assert err.status == status
        assert c.stats()["retries"] == 0
    assert raw.count(f"status/{status}", EPC) == 1


async def test_500_then_success_is_retried(raw: RawServer) -> None:
    async with client(raw.template("flaky/2"), retries=2) as c:
        result = await c.get(EPC)
        assert result.object.dims.length == 30
        stats = c.stats()
    assert raw.count("flaky/2", EPC) == 3
    assert stats["retries"] == 2 and stats["requests"] == 3 and stats["errors"] == 0


@pytest.mark.parametrize("status", [500, 502, 503])
async def test_5xx_until_retries_run_out(raw: RawServer, status: int) -> None:
    async with client(raw.template(f"status/{status}"), retries=2) as c:
        err = await fails(c, EPC, "bad_status", f"HTTP {status}")
        assert "after 3 attempts" in str(err) and err.status == status
        assert c.stats()["errors_bad_status"] == 1
    assert raw.count(f"status/{status}", EPC) == 3


async def test_no_retries_when_configured(raw: RawServer) -> None:
    async with client(raw.template("status/503"), retries=0) as c:
        err = await fails(c, EPC, "bad_status")
        assert "attempts" not in str(err)
    assert raw.count("status/503", EPC) == 1


async def test_connection_refused_is_retried_then_unreachable() -> None:
    port = free_port()
    async with client(f"http://127.0.0.1:{port}/{{epc}}.xml", retries=2) as c:
        err = await fails(c, EPC, "unreachable", f"cannot connect to the PML store http://127.0.0.1:{port}")
        assert "after 3 attempts" in str(err)
        assert isinstance(err.__cause__, httpx.ConnectError)
        stats = c.stats()
    assert stats["requests"] == 3 and stats["retries"] == 2 and stats["errors_unreachable"] == 1


@pytest.mark.parametrize("mode", ["close", "garbage"])
async def test_dropped_connection_or_garbage_is_unreachable_after_retries(raw: RawServer, mode: str) -> None:
    async with client(raw.template(mode), retries=1) as c:
        await fails(c, EPC, "unreachable", "dropped the connection")
    assert raw.count(mode, EPC) == 2


async def test_redirects_are_not_followed(raw: RawServer) -> None:
    epc = "3034257BF7194E40000030FF"
    async with client(raw.template("redirect")) as c:
        await fails(c, epc, "bad_status", "HTTP 302")
    assert raw.count("redirect", epc) == 1 and raw.count("ok", epc) == 0


async def test_compressed_answers_are_refused(raw: RawServer) -> None:
    async with client(raw.template("gzip")) as c:
        await fails(c, EPC, "bad_status", "Content-Encoding 'gzip'")
    _, headers = next(item for item in reversed(raw.seen) if item[0].startswith("/gzip/"))
    assert headers["accept-encoding"] == "identity"


# ---------------------------------------------------------------------------- stalls and huge bodies


async def test_stalled_response_times_out_without_retry(raw: RawServer) -> None:
    async with client(raw.template("stall"), read_timeout_s=0.3, retries=2) as c:
        err = await fails(c, EPC, "timeout", "sent nothing for 0.3 s")
        assert err.http_status == 504
        assert c.stats()["errors_timeout"] == 1
    assert raw.count("stall", EPC) == 1


async def test_body_that_stops_midway_times_out(raw: RawServer) -> None:
    async with client(raw.template("stall-body"), read_timeout_s=0.3) as c:
        await fails(c, EPC, "timeout")


async def test_drip_feed_hits_the_deadline(raw: RawServer) -> None:
    # One byte every 50 ms never trips the 1 s read timeout; the per-attempt deadline stops it.
    async with client(raw.template("drip"), read_timeout_s=1.0, deadline_s=0.5) as c:
        await fails(c, EPC, "timeout", "did not deliver")
    assert raw.count("drip", EPC) == 1


async def test_endless_chunked_body_is_cut_at_the_limit(raw: RawServer) -> None:
    async with client(raw.template("endless"), max_bytes=10_000) as c:
        err = await fails(c, EPC, "too_large", "more than the limit of 10000 bytes (stopped reading)")
        assert err.http_status == 502


async def test_huge_content_length_is_refused_before_reading(raw: RawServer) -> None:
    async with client(raw.template("huge")) as c:
        await fails(c, EPC, "too_large", "10000000 bytes (Content-Length)")


async def test_limit_applies_to_store_documents(store: StoreServer) -> None:
    store.write(EPC, format_pml(EPC, 3, 2, 1).replace(b"</PML>", b"<!--" + b"x" * 5000 + b"--></PML>"))
    async with client(store.template, max_bytes=4000) as c:
        await fails(c, EPC, "too_large", "Content-Length")


# ------------------------------------------------------------------------------------ bad documents

XXE = """<?xml version="1.0"?>
<!DOCTYPE PML [<!ENTITY xxe SYSTEM "{url}">]>
<PML><EPC>{epc}</EPC><VAL LABEL="LENGTH">&xxe;</VAL></PML>"""
LAUGHS = """<?xml version="1.0"?>
<!DOCTYPE PML [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">
<!ENTITY c "&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;"><!ENTITY d "&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;">]>
<PML><EPC>&d;</EPC></PML>"""


async def test_xxe_is_refused_and_nothing_is_fetched(raw: RawServer, store: StoreServer) -> None:
    target = f"{raw.url}/ok/{OTHER}.xml"
    store.write(EPC, XXE.format(url=target, epc=EPC).encode())
    async with client(store.template) as c:
        await fails(c, EPC, "unsafe", "entit")
        store.write(EPC, XXE.format(url="file:///etc/passwd", epc=EPC).encode())
        err = await fails(c, EPC, "unsafe")
        assert "root" not in str(err)
        assert c.stats()["errors_unsafe"] == 2
    assert raw.count("ok", OTHER) == 0


async def test_entity_expansion_is_refused(store: StoreServer) -> None:
    store.write(EPC, LAUGHS.encode())
    async with client(store.template) as c:
        await fails(c, EPC, "unsafe")


async def test_epc_mismatch(store: StoreServer) -> None:
    store.write(EPC, format_pml(OTHER, 3, 2, 1))
    async with client(store.template) as c:
        await fails(c, EPC, "epc_mismatch", f"PML is for EPC {OTHER}, not {EPC}")


@pytest.mark.parametrize(
    ("body", "kind", "fragment"),
    [
        (b"<PML><EPC>" + EPC.encode() + b"</EPC><VAL LABEL='LENGTH'>1", "malformed", "not well-formed"),
        (b"<html>502 Bad Gateway</html>", "malformed", "root element is <html>"),
        (b"", "malformed", "empty"),
        (
            format_pml(EPC, 3, 2, 1).replace(b'<VAL LABEL="HEIGHT">1</VAL>', b""),
            "bad_dimensions",
            "no HEIGHT",
        ),
        (
            format_pml(EPC, 3, 2, 1).replace(b">1<", b">0<"),
            "bad_dimensions",
            "HEIGHT must be positive, got 0",
        ),
        (
            format_pml(EPC, 3, 2, 1).replace(b">1<", b">-1<"),
            "bad_dimensions",
            "HEIGHT must be positive, got -1",
        ),
        (
            format_pml(EPC, 3, 2, 1).replace(b">1<", b">one<"),
            "bad_dimensions",
            "HEIGHT is not a number: 'one'",
        ),
    ],
)
async def test_bad_documents_over_http(store: StoreServer, body: bytes, kind: str, fragment: str) -> None:
    store.write(EPC, body)
    async with client(store.template, retries=2) as c:
        await fails(c, EPC, kind, fragment)
        assert c.stats()["retries"] == 0  # a bad document is not retried
        assert c.peek(EPC) is None


# ---------------------------------------------------------------------------- cache and revalidation


async def test_fresh_copy_is_served_without_asking(store: StoreServer) -> None:
    store.write(EPC)
    async with client(store.template, ttl_s=60) as c:
        for _ in range(5):
            await c.get(EPC)
        assert c.stats()["hits"] == 4
    assert store.served(EPC) == 1 and store.not_modified(EPC) == 0


async def test_expired_copy_is_revalidated_with_a_304(store: StoreServer) -> None:
    store.write(EPC)
    async with client(store.template, ttl_s=0) as c:
        first = await c.get(EPC)
        second = await c.get(EPC)
        assert second.object == first.object and not second.stale
        assert second.fetched_at >= first.fetched_at
        stats = c.stats()
    assert store.served(EPC) == 1 and store.not_modified(EPC) == 1
    assert stats["expired"] == 1 and stats["revalidations"] == 1 and stats["refreshes"] == 0


async def test_changed_document_replaces_the_copy(store: StoreServer) -> None:
    path = store.write(EPC, dims=(30, 20, 10))
    async with client(store.template, ttl_s=0) as c:
        assert (await c.get(EPC)).object.dims.length == 30
        store.write(EPC, dims=(40, 20, 10))
        os.utime(path, (time.time() + 5, time.time() + 5))
        assert (await c.get(EPC)).object.dims.length == 40
        assert c.stats()["refreshes"] == 1
    assert store.served(EPC) == 2


async def test_store_going_down_serves_the_stale_copy(tmp_path: Path) -> None:
    server = StoreServer(tmp_path).start()
    server.write(EPC)
    try:
        async with client(server.template, ttl_s=0, stale_retry_s=0, retries=1) as c:
            good = await c.get(EPC)
            server.stop()
            stale = await c.get(EPC)
            assert stale.stale and stale.object == good.object
            assert stale.fetched_at == good.fetched_at and stale.source_url == good.source_url
            again = await c.get(EPC)
            assert again.stale
            stats = c.stats()
            assert stats["stale_served"] == 2 and stats["errors_unreachable"] == 2
            peeked = c.peek(EPC)
            assert peeked is not None and peeked.stale
            assert not await c.check()
            assert c.last_check_error and "does not answer" in c.last_check_error
    finally:
        server.stop()


async def test_while_down_the_store_is_not_asked_again_within_stale_retry(raw: RawServer) -> None:
    raw.switch["down"] = 200
    async with client(raw.template("switch/down"), ttl_s=0, stale_retry_s=60, retries=0) as c:
        await c.get(EPC)
        raw.switch["down"] = 503
        assert (await c.get(EPC)).stale
        assert (await c.get(EPC)).stale
        assert (await c.get(EPC)).stale
        stats = c.stats()
    assert raw.count("switch/down", EPC) == 2
    assert stats["stale_served"] == 3 and stats["errors_bad_status"] == 1


async def test_stale_on_timeout_but_not_on_404(raw: RawServer) -> None:
    raw.switch["gone"] = 200
    async with client(raw.template("switch/gone"), ttl_s=0, stale_retry_s=0, retries=0) as c:
        await c.get(EPC)
        raw.switch["gone"] = 500
        assert (await c.get(EPC)).stale
        raw.switch["gone"] = 404
        await fails(c, EPC, "unknown_epc")
        assert c.peek(EPC) is None  # the store said it is gone: the old copy is dropped
        await fails(c, EPC, "unknown_epc")


async def test_hundred_concurrent_requests_share_one_fetch(store: StoreServer) -> None:
    store.write(EPC)
    async with client(store.template) as c:
        results = await asyncio.gather(*(c.get(EPC) for _ in range(100)))
        stats = c.stats()
    assert store.served(EPC) == 1
    assert len({id(r.object) for r in results}) == 1
    assert stats["misses"] == 1 and stats["coalesced"] == 99 and stats["requests"] == 1


async def test_concurrent_failures_share_one_fetch_too(raw: RawServer) -> None:
    async with client(raw.template("status/418")) as c:
        outcomes = await asyncio.gather(*(c.get(OTHER) for _ in range(20)), return_exceptions=True)
    assert all(isinstance(o, PmlError) and o.kind == "bad_status" for o in outcomes)
    assert raw.count("status/418", OTHER) == 1


async def test_a_cancelled_waiter_does_not_cancel_the_shared_fetch(raw: RawServer) -> None:
    epc = "3034257BF7194E8000000001"
    async with client(raw.template("slow/300")) as c:
        first = asyncio.ensure_future(c.get(epc))
        second = asyncio.ensure_future(c.get(epc))
        await asyncio.sleep(0.05)
        first.cancel()
        result = await second
        assert result.object.epc == epc
        with pytest.raises(asyncio.CancelledError):
            await first
    assert raw.count("slow/300", epc) == 1


async def test_cache_is_bounded(store: StoreServer) -> None:
    epcs = [f"3034257BF7194E40000030{i:02X}" for i in range(5)]
    for epc in epcs:
        store.write(epc)
    async with client(store.template, max_entries=3) as c:
        for epc in epcs:
            await c.get(epc)
        stats = c.stats()
        assert stats["entries"] == 3 and stats["evictions"] == 2
        assert c.peek(epcs[0]) is None and c.peek(epcs[-1]) is not None
        await c.get(epcs[0])  # evicted: fetched again
        assert c.stats()["misses"] == 6
        c.invalidate(epcs[0])
        assert c.peek(epcs[0]) is None
        c.invalidate()
        assert c.stats()["entries"] == 0


# --------------------------------------------------------------------------------------- file://


async def test_file_template(tmp_path: Path) -> None:
    (tmp_path / f"{EPC}.xml").write_bytes(format_pml(EPC, 10, 5, 2, unit="in"))
    template = (tmp_path / "{epc}.xml").as_uri().replace("%7Bepc%7D", "{epc}")
    async with client(template, ttl_s=0) as c:
        result = await c.get(EPC)
        assert result.object.unit == "in" and result.object.dims.length == 10
        assert result.source_url.startswith("file://")
        assert (await c.get(EPC)).object == result.object
        assert c.stats()["revalidations"] == 1  # unchanged file: not read again
        assert await c.check()
        await fails(c, OTHER, "unknown_epc", "no PML file")
        (tmp_path / f"{OTHER}.xml").write_bytes(b"x" * 70_000)
        await fails(c, OTHER, "too_large", "70000 bytes")
        (tmp_path / f"{OTHER}.xml").unlink()
        (tmp_path / f"{OTHER}.xml").mkdir()
        await fails(c, OTHER, "unreachable", "not a regular file")


async def test_file_template_with_missing_directory(tmp_path: Path) -> None:
    async with client(f"file://{tmp_path}/nowhere/{{epc}}.xml") as c:
        assert not await c.check()
        assert c.last_check_error and "does not exist" in c.last_check_error
        await fails(c, EPC, "unknown_epc")


# ------------------------------------------------------------------------------ check, config, close


async def test_check(store: StoreServer, raw: RawServer) -> None:
    async with client(store.template) as c:
        assert await c.check() and c.last_check_error is None
    async with client(raw.template("ok")) as c:
        assert await c.check()  # any answer counts, even a 404
    async with client(f"http://127.0.0.1:{free_port()}/{{epc}}.xml") as c:
        assert not await c.check()


@pytest.mark.parametrize(
    ("template", "kw", "fragment"),
    [
        ("http://127.0.0.1:8081/pml.xml", {}, "must contain {epc}"),
        ("ftp://127.0.0.1/{epc}.xml", {}, "http://, https:// or file://"),
        ("{epc}.xml", {}, "http://, https:// or file://"),
        ("http:///{epc}.xml", {}, "no host"),
        ("file://otherhost/{epc}.xml", {}, "must be local"),
        ("http://127.0.0.1/{epc}.xml", {"default_unit": "ft"}, "unknown default unit"),
        ("http://127.0.0.1/{epc}.xml", {"read_timeout_s": 0}, "read_timeout_s must be positive"),
        ("http://127.0.0.1/{epc}.xml", {"retries": -1}, "retries"),
        ("http://127.0.0.1/{epc}.xml", {"max_entries": 0}, "max_entries"),
    ],
)
async def test_bad_configuration(template: str, kw: dict[str, object], fragment: str) -> None:
    with pytest.raises(
        ValueError, match=fragment.replace("{", r"\{").replace("}", r"\}").replace(".", r"\.")
    ):
        PmlClient(template, **kw)  # type: ignore[arg-type]


async def test_close_cancels_inflight_and_refuses_new_lookups(raw: RawServer) -> None:
    c = client(raw.template("stall"), read_timeout_s=10)
    pending = asyncio.ensure_future(c.get(EPC))
    await asyncio.sleep(0.05)
    await c.aclose()
    await c.aclose()  # idempotent
    with pytest.raises(asyncio.CancelledError):
        await pending
    with pytest.raises(RuntimeError, match="closed"):
        await c.get(EPC)


async def test_stats_has_every_error_kind() -> None:
    async with client("http://127.0.0.1:9/{epc}.xml") as c:
        stats = c.stats()
    assert {f"errors_{k}" for k in KINDS} <= set(stats)
    assert all(isinstance(v, int) and v == 0 for v in stats.values())


# ------------------------------------------------------------------ unit test with a MockTransport


async def test_conditional_headers_and_retry_policy_with_mock_transport() -> None:
    calls: list[httpx.Request] = []
    body = format_pml(EPC, 3, 2, 1)

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        if len(calls) == 1:
            return httpx.Response(503)
        if "if-none-match" in request.headers:
            assert request.headers["if-none-match"] == '"v1"'
            assert request.headers["if-modified-since"] == "Tue, 01 Jan 2030 00:00:00 GMT"
            return httpx.Response(304, headers={"ETag": '"v1"'})
        return httpx.Response(
            200, content=body, headers={"ETag": '"v1"', "Last-Modified": "Tue, 01 Jan 2030 00:00:00 GMT"}
        )

    async with PmlClient(
        "http://store.test/{epc}.xml", transport=httpx.MockTransport(handler), ttl_s=0, backoff_s=0
    ) as c:
        assert (await c.get(EPC)).object.dims.length == 3
        assert (await c.get(EPC)).object.dims.length == 3
        stats = c.stats()
    assert len(calls) == 3 and stats["retries"] == 1 and stats["revalidations"] == 1
    assert all(r.headers["accept-encoding"] == "identity" for r in calls)


async def test_mock_transport_errors_map_to_kinds() -> None:
    def refuse(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectTimeout("timed out", request=request)

    async with PmlClient(
        "http://store.test/{epc}.xml", transport=httpx.MockTransport(refuse), retries=1, backoff_s=0
    ) as c:
        err = await fails(c, EPC, "unreachable", "ConnectTimeout")
        assert c.stats()["requests"] == 2

    def read_timeout(request: httpx.Request) -> httpx.Response:
        raise httpx.ReadTimeout("slow", request=request)

    async with PmlClient("http://store.test/{epc}.xml", transport=httpx.MockTransport(read_timeout)) as c:
        err = await fails(c, EPC, "timeout")
        assert isinstance(err.__cause__, httpx.ReadTimeout)
        assert c.stats()["requests"] == 1
