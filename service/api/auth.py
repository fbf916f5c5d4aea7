"""API keys: who is calling. Off unless ``GRASP_API_KEYS`` or ``GRASP_API_KEYS_FILE`` is set; then every ``/v1``
route needs ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``, and a missing or unknown key is a 401.

Only the sha256 of each key is held; a presented key is hashed and compared with every stored digest in constant
time. Keys are never logged: the request log and the job records carry the key's name.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from collections.abc import Iterable
from dataclasses import dataclass

from fastapi import Depends, Request
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from service.settings import Settings

NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
DIGEST = re.compile(r"^[0-9a-f]{64}$")
KEY_PREFIX = "gsk_"
REALM = "grasp-service"

bearer_scheme = HTTPBearer(auto_error=False, scheme_name="bearer",
                           description="`Authorization: Bearer <key>` with an API key (`grasp-service keys new`).")
header_scheme = APIKeyHeader(name="X-API-Key", auto_error=False, scheme_name="apiKeyHeader",
                             description="`X-API-Key: <key>`, the same keys as the bearer scheme.")


class Unauthenticated(Exception):
    """No key (``invalid=False``), or a key this deployment does not know (``invalid=True``): HTTP 401."""

    def __init__(self, message: str, *, invalid: bool) -> None:
        super().__init__(message)
        self.message = message
        self.invalid = invalid


class KeyFileError(ValueError):
    """A malformed ``GRASP_API_KEYS`` value or key file line (the service refuses to start)."""


@dataclass(frozen=True)
class Caller:
    """The authenticated caller: the name of its key. ``None`` in its place means keys are off."""

    name: str


def digest(key: str) -> str:
    """The sha256 hex digest under which a key is stored."""
    return hashlib.sha256(key.encode()).hexdigest()


def new_key() -> str:
    """A fresh random key (256 bits, URL-safe)."""
    return KEY_PREFIX + secrets.token_urlsafe(32)


def file_line(name: str, key: str) -> str:
    """The ``GRASP_API_KEYS_FILE`` line of a key."""
    check_name(name)
    return f"{name} {digest(key)}"


def check_name(name: str) -> str:
    if not NAME.match(name):
        raise KeyFileError(f"key name {name!r} must be 1-64 characters of letters, digits, '_', '.' or '-'")
    return name


class ApiKeys:
    """The deployment's keys as (name, sha256 digest) pairs; empty means keys are off."""

    def __init__(self, entries: Iterable[tuple[str, str]] = ()) -> None:
        self.entries: list[tuple[str, bytes]] = []
        seen: set[str] = set()
        for name, hexdigest in entries:
            check_name(name)
            if name in seen:
                raise KeyFileError(f"key name {name!r} appears twice")
            if not DIGEST.match(hexdigest):
                raise KeyFileError(f"the digest of key {name!r} is not 64 lowercase hex digits (sha256)")
            seen.add(name)
            self.entries.append((name, bytes.fromhex(hexdigest)))

    @property
    def enabled(self) -> bool:
        return bool(self.entries)

    @classmethod
    def from_settings(cls, settings: Settings) -> ApiKeys:
        """Keys from ``GRASP_API_KEYS`` (``name:key,...``) and ``GRASP_API_KEYS_FILE`` (``name sha256hex`` lines)."""
        entries: list[tuple[str, str]] = []
        for pair in (settings.api_keys or "").split(","):
            if not pair.strip():
                continue
            name, sep, key = pair.strip().partition(":")
            if not sep or not key:
                raise KeyFileError("GRASP_API_KEYS holds `name:key` pairs separated by commas")
            entries.append((name, digest(key)))
        if settings.api_keys_file is not None:
            entries += parse_key_file(settings.api_keys_file.read_text())
        return cls(entries)

    def identify(self, key: str) -> str | None:
        """The name of ``key``, or None; every stored digest is compared, each in constant time."""
        presented = hashlib.sha256(key.encode()).digest()
        found = None
        for name, stored in self.entries:
            if hmac.compare_digest(presented, stored) and found is None:
                found = name
        return found


def parse_key_file(text: str) -> list[tuple[str, str]]:
    """(name, digest) pairs of a key file; blank lines and ``#`` comments are skipped."""
    out = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise KeyFileError(f"key file line {number}: expected `name sha256hex`")
        out.append((parts[0], parts[1].lower()))
    return out


def presented_key(bearer: HTTPAuthorizationCredentials | None, header: str | None) -> str | None:
    """The key a request presents: the bearer token, else the ``X-API-Key`` header."""
    if bearer is not None and bearer.credentials:
        return bearer.credentials
    return header or None


def authenticate(request: Request, bearer: HTTPAuthorizationCredentials | None = Depends(bearer_scheme),
                 header: str | None = Depends(header_scheme)) -> Caller | None:
    """The caller of a protected route (None when keys are off); :class:`Unauthenticated` otherwise."""
    keys: ApiKeys = request.app.state.api_keys
    if not keys.enabled:
        return None
    key = presented_key(bearer, header)
    if key is None:
        raise Unauthenticated("an API key is required: send `Authorization: Bearer <key>` or `X-API-Key: <key>`",
                              invalid=False)
    name = keys.identify(key)
    if name is None:
        raise Unauthenticated("unknown API key", invalid=True)
    request.state.key_name = name
    return Caller(name)


def owner_of(caller: Caller | None) -> str | None:
    """The job owner a caller acts as: its key name, or None (every job) when keys are off."""
    return caller.name if caller is not None else None


def metrics_access(request: Request, bearer: HTTPAuthorizationCredentials | None = Depends(bearer_scheme),
                   header: str | None = Depends(header_scheme)) -> None:
    """``/metrics`` needs a key like the API unless ``GRASP_METRICS_PUBLIC`` is set."""
    if not request.app.state.settings.metrics_public:
        authenticate(request, bearer, header)
