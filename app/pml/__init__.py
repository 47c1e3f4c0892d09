"""PML over HTTP (thesis ch. 6, 10.5; SPEC §7): the parser, the caching client and the demo store.

`parse_pml` turns a document into a `PmlObject`; `PmlClient` fetches by EPC through a URL template;
every failure is a `PmlError` with a `kind`. The store server lives in `app.pml.store_server` and is
not imported here, so that the service does not pull in Starlette routing it does not need.
"""

from app.pml.client import PmlClient, PmlResult
from app.pml.errors import KINDS, PmlError, PmlErrorKind
from app.pml.parser import PmlObject, format_pml, parse_pml

__all__ = [
    "KINDS",
    "PmlClient",
    "PmlError",
    "PmlErrorKind",
    "PmlObject",
    "PmlResult",
    "format_pml",
    "parse_pml",
]
