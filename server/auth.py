"""Bearer tokens and roles.

A token is `rtho_<prefix>_<secret>` from `secrets.token_urlsafe`; the database keeps only the
prefix (for lookup), a per-token random salt and sha256(salt + token), compared in constant time.
Roles: viewer ⊂ operator ⊂ admin; `agent` is separate: register, claim, heartbeat, upload and
interrupt its own tests, read and store identifications, /api/me. It reads nothing else.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Callable
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.models import Token, User

ROLES = ("viewer", "operator", "admin", "agent")
_RANK = {"viewer": 1, "operator": 2, "admin": 3}


@dataclass(frozen=True)
class Principal:
    """The authenticated caller."""

    user_id: int
    name: str
    role: str
    token_id: int


def allows(role: str, required: str) -> bool:
    """Whether a caller with `role` may use an endpoint that requires `required`."""
    if required == "agent":
        return role == "agent"
    if required == "viewer_or_agent":
        return role == "agent" or _RANK.get(role, 0) >= _RANK["viewer"]
    if required == "agent_or_operator":
        return role == "agent" or _RANK.get(role, 0) >= _RANK["operator"]
    return _RANK.get(role, 0) >= _RANK.get(required, 99)


def _hash(salt: str, token: str) -> str:
    return hashlib.sha256((salt + token).encode()).hexdigest()


def create_token(session: Session, name: str, role: str) -> str:
    """Create a user with a fresh token and return the token (shown only once)."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    user = User(name=name, role=role)
    session.add(user)
    session.flush()
    prefix = secrets.token_hex(6)
    token = f"rtho_{prefix}_{secrets.token_urlsafe(32)}"
    salt = secrets.token_hex(16)
    session.add(Token(user_id=user.id, prefix=prefix, salt=salt, hash=_hash(salt, token)))
    session.flush()
    return token


def authenticate(session: Session, token: str) -> Principal | None:
    """The principal owning `token`, or None."""
    parts = token.split("_", 2)
    if len(parts) != 3 or parts[0] != "rtho":
        return None
    rows = session.execute(
        select(Token, User)
        .join(User, User.id == Token.user_id)
        .where(Token.prefix == parts[1], Token.revoked.is_(False))
    ).all()
    for tok, user in rows:
        if hmac.compare_digest(tok.hash, _hash(tok.salt, token)):
            return Principal(user_id=user.id, name=user.name, role=user.role, token_id=tok.id)
    return None


def revoke_token(session: Session, token_id: int) -> bool:
    """Mark a token revoked; False if there is no such token. The secret stays unusable."""
    tok = session.get(Token, token_id)
    if tok is None:
        return False
    tok.revoked = True
    return True


def list_tokens(session: Session) -> list[dict[str, object]]:
    """Token holders (never the secrets)."""
    rows = session.execute(
        select(Token, User).join(User, User.id == Token.user_id).order_by(Token.id)
    ).all()
    return [
        {
            "id": tok.id,
            "name": user.name,
            "role": user.role,
            "prefix": tok.prefix,
            "created_at": tok.created_at.isoformat(),
            "revoked": tok.revoked,
        }
        for tok, user in rows
    ]


def role_checker(required: str) -> Callable[[str], bool]:
    """A predicate `role -> allowed` for `required` (used by the FastAPI dependency)."""
    return lambda role: allows(role, required)
