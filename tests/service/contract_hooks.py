"""Schemathesis hooks of the HTTP contract test (``SCHEMATHESIS_HOOKS``, test_http_contract.py).

``POST /v1/sessions`` has one rule that a JSON Schema cannot state, because it relates two fields:
the principal point lies inside the image (-0.5 ≤ cx ≤ width − 0.5, -0.5 ≤ cy ≤ height − 0.5). The
schema bounds cx and cy by the largest image; ``map_case`` moves the principal point of a body
generated as valid inside its own image, so that every other limit of the schema is checked
against the server as it is: a valid body must be accepted. ``snapshot_bytes`` reads a snapshot
(``application/octet-stream``) so that its link to ``POST /v1/sessions:resume`` can send it back.
"""

from __future__ import annotations

import schemathesis
from schemathesis.transport.serialization import Binary

CREATE_SESSION = "POST /v1/sessions"


def _number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


@schemathesis.hook
def map_case(ctx, case):
    meta = case.meta
    if ctx.operation is None or ctx.operation.label != CREATE_SESSION or meta is None:
        return case
    body = case.body
    if meta.generation.mode.is_positive and isinstance(body, dict):
        for c, side in (("cx", "width"), ("cy", "height")):
            if _number(body.get(c)) and _number(body.get(side)):
                body[c] = min(body[c], body[side] - 0.5)
    return case


@schemathesis.deserializer("application/octet-stream")
def snapshot_bytes(ctx, response):
    """A snapshot's bytes as they are (a binary string to the schema), for the link from the
    snapshot to ``POST /v1/sessions:resume``."""
    return Binary(response.content)
