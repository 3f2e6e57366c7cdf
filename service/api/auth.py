"""Credentials: the optional API keys of ``/v1/*`` and the admin bearer token.

Both comparisons run in constant time (:func:`hmac.compare_digest`) so response timing does not
reveal how much of a guess was right, and neither credential is ever logged or echoed back.
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Iterable

from fastapi import Request

from service.api.errors import Unauthorized

__all__ = [
    "API_KEY_HEADER",
    "check_admin_token",
    "check_api_key",
    "constant_time_in",
    "parse_bearer",
    "principal_of",
]

API_KEY_HEADER = "X-API-Key"


def constant_time_in(candidate: str, secrets: Iterable[str]) -> bool:
    """Whether ``candidate`` equals one of ``secrets``, comparing each in constant time.

    Parameters
    ----------
    candidate : str
        The value the client sent.
    secrets : iterable of str
        The accepted values. Every one is compared, so the time does not depend on which matched.

    Returns
    -------
    bool
        True when one of ``secrets`` matches.
    """
    given = candidate.encode("utf-8")
    found = False
    for secret in secrets:
        found |= hmac.compare_digest(given, secret.encode("utf-8"))
    return found


def parse_bearer(header: str | None) -> str | None:
    """Return the token of an ``Authorization: Bearer <token>`` header, or ``None``."""
    if not header:
        return None
    scheme, _, token = header.strip().partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        return None
    return token.strip()


def check_api_key(request: Request, api_keys: tuple[str, ...]) -> None:
    """Refuse a ``/v1/*`` call without a valid ``X-API-Key`` when keys are configured.

    Parameters
    ----------
    request : Request
        The incoming request.
    api_keys : tuple of str
        Accepted keys; empty means the API is open.

    Raises
    ------
    Unauthorized
        When keys are configured and the header is missing or matches none.
    """
    if not api_keys:
        return
    given = request.headers.get(API_KEY_HEADER)
    if given is None:
        raise Unauthorized(f"this server needs an API key: send it in the {API_KEY_HEADER} header")
    if not constant_time_in(given, api_keys):
        raise Unauthorized(f"the {API_KEY_HEADER} header does not hold a valid API key")


def check_admin_token(authorization: str | None, admin_token: str) -> None:
    """Refuse an admin call without the right bearer token.

    Parameters
    ----------
    authorization : str or None
        The ``Authorization`` header as sent.
    admin_token : str
        The configured (or generated) admin token.

    Raises
    ------
    Unauthorized
        When the header is missing, not a bearer token, or the token is wrong.
    """
    challenge = {"WWW-Authenticate": 'Bearer realm="kinemetric-admin"'}
    token = parse_bearer(authorization)
    if token is None:
        raise Unauthorized(
            "admin endpoints need 'Authorization: Bearer <admin token>' (the token is "
            "KINEMETRIC_ADMIN_TOKEN, or the admin_token file in the data folder)",
            headers=challenge,
        )
    if not constant_time_in(token, (admin_token,)):
        raise Unauthorized("the admin token is wrong", headers=challenge)


def principal_of(request: Request, api_keys: tuple[str, ...], admin_token: str) -> str:
    """Name who makes a call, for records such as feedback pairs; never the secret itself.

    Parameters
    ----------
    request : Request
        The incoming request (its credentials were already checked by the route's guards).
    api_keys : tuple of str
        The configured API keys.
    admin_token : str
        The admin token.

    Returns
    -------
    str
        ``"admin"`` for a valid admin bearer token; ``"key:<12 hex digits>"``, the start of the
        SHA-256 of the valid API key sent (it tells keys apart without revealing one); otherwise
        ``"anonymous"`` (a server without API keys).
    """
    token = parse_bearer(request.headers.get("authorization"))
    if token is not None and constant_time_in(token, (admin_token,)):
        return "admin"
    given = request.headers.get(API_KEY_HEADER)
    if given is not None and api_keys and constant_time_in(given, api_keys):
        return "key:" + hashlib.sha256(given.encode("utf-8")).hexdigest()[:12]
    return "anonymous"
