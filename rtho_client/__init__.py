"""The RTHO client package: the wire contract, the JSON codec and the typed httpx client.

What an agent, the CLI or a script needs to talk to an RTHO server, without the server: it
depends on httpx, pydantic and the standard library only (tests/unit/test_architecture.py
enforces it). The server imports `rtho_client.wire` for its request and answer models.

    from rtho_client import RthoClient, ApiError, ClaimedTest, ResultMeta
"""

from __future__ import annotations

from rtho_client.client import ApiError, RthoClient, new_claim_key
from rtho_client.wire import ClaimedTest, HeartbeatReply, RecordRef, ResultMeta

__all__ = [
    "ApiError",
    "ClaimedTest",
    "HeartbeatReply",
    "RecordRef",
    "ResultMeta",
    "RthoClient",
    "new_claim_key",
]
