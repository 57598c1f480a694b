"""Secrets of the remote link: the bearer token and the CURVE key files.

ZeroMQ has no TLS; its CURVE mechanism (CurveZMQ: Curve25519 key exchange, encrypted and
authenticated frames) plays that role. The server holds a key pair in a ZeroMQ certificate file
(``zmq.auth.create_certificates`` writes one; the file is parsed as text, never executed), clients
hold the server's public key. Who may use the cores is decided by the bearer token, compared in
constant time, and already at the ZeroMQ handshake (:mod:`nmhw.remote.zap`): without CURVE the
token is the PLAIN mechanism's password; with CURVE the client's key pair is derived from the
token (:func:`token_curve_keypair`), so the server knows the one client key to accept.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
from pathlib import Path

import zmq
import zmq.auth
import zmq.utils.z85

from nmhw.errors import ConfigError


def new_token() -> str:
    """A fresh random bearer token (256 bits, URL-safe)."""
    return secrets.token_urlsafe(32)


def read_token_file(path: str | os.PathLike[str]) -> str:
    """The token in ``path`` (surrounding whitespace stripped)."""
    path = Path(path)
    try:
        token = path.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read the token file {path}: {exc}") from None
    if not token:
        raise ConfigError(f"the token file {path} is empty; put a long random token in it")
    return check_token(token, f"the token in {path}")


MAX_TOKEN_BYTES = 255
"""The longest password ZeroMQ's PLAIN handshake carries (one length byte)."""


def check_token(token: str, what: str = "the bearer token") -> str:
    """``token`` if a PLAIN handshake can carry it: with a longer one a server would start and
    no client could ever connect (libzmq's ``Invalid argument``)."""
    size = len(token.encode("utf-8"))
    if not 0 < size <= MAX_TOKEN_BYTES:
        raise ConfigError(
            f"{what} has {size} bytes; a token has 1 to {MAX_TOKEN_BYTES} (`nmhw serve` makes "
            "a 43-character one when given none)"
        )
    return token


def token_matches(given: object, expected: str) -> bool:
    """Constant-time comparison of a client's token with the server's."""
    if not isinstance(given, str):
        return False
    return hmac.compare_digest(given.encode("utf-8"), expected.encode("utf-8"))


PLAIN_USERNAME = b"nmhw"
"""The PLAIN mechanism's user name; the password is the bearer token."""


def token_curve_keypair(token: str) -> tuple[bytes, bytes]:
    """``(public, secret)`` Z85 CURVE keys derived from ``token``: every holder of the token makes
    the same pair, and the server accepts only its public key at the handshake. The client's
    long-term key travels encrypted, and each session still has its own short-term keys."""
    seed = hashlib.blake2b(token.encode("utf-8"), digest_size=32, person=b"nmhw-curve-key").digest()
    secret = zmq.utils.z85.encode(seed)
    return zmq.curve_public(secret), secret


def load_curve_keys(path: str | os.PathLike[str], *, secret: bool) -> tuple[bytes, bytes | None]:
    """``(public, secret)`` keys from a ZeroMQ certificate file; ``secret`` demands the secret
    half."""
    if not zmq.has("curve"):
        raise ConfigError("this libzmq was built without CURVE support; install pyzmq's wheels")
    try:
        public, secret_key = zmq.auth.load_certificate(os.fspath(path))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot read the CURVE key file {path}: {exc}") from None
    if secret and secret_key is None:
        raise ConfigError(
            f"{path} holds only a public key; the server needs the '.key_secret' file "
            "written by zmq.auth.create_certificates"
        )
    return public, secret_key
