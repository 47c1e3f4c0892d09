"""Helpers shared by the routers."""

from __future__ import annotations

from starlette.requests import HTTPConnection

from app.epc import InvalidEpc, normalize_epc
from app.service.problems import ProblemError
from app.service.service import Service


def service_of(conn: HTTPConnection) -> Service:
    svc: Service = conn.app.state.service
    return svc


def parse_epc(text: str) -> str:
    """The canonical EPC, or a 422 problem saying why `text` is not one (it never reaches a URL)."""
    try:
        return normalize_epc(text)
    except InvalidEpc as exc:
        raise ProblemError(422, "Not an EPC", str(exc), kind="invalid-epc") from None
