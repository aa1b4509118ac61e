"""Documents in the audit log: a small one is copied into its entry, a large one is recorded by
its SHA-256 digest and size.

The audit log says who changed what and when; the document itself (a protocol, a reference
profile with its uploaded CSV table) is in its own row, and a copy of a megabyte in every entry
would make the log the biggest table for nothing. The digest is taken over the document's
canonical JSON (:func:`canonical_json`: keys sorted, no spaces, UTF-8), so anyone can check
that the row still holds what was audited.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

INLINE_AUDIT_BYTES = 4096
"""The largest document (in bytes of canonical JSON) an audit entry holds a copy of."""


def canonical_json(document: Any) -> bytes:
    """``document`` as JSON with sorted keys and no spaces, UTF-8 encoded."""
    return json.dumps(document, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode(
        "utf-8"
    )


def audited_document(document: Any) -> Any:
    """What an audit entry records of ``document``: the document itself up to
    :data:`INLINE_AUDIT_BYTES`, else ``{"sha256": <hex digest>, "size_bytes": <size>}`` of its
    canonical JSON."""
    encoded = canonical_json(document)
    if len(encoded) <= INLINE_AUDIT_BYTES:
        return document
    return {"sha256": hashlib.sha256(encoded).hexdigest(), "size_bytes": len(encoded)}
