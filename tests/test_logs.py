"""Logs as the CLI configures them: secrets never appear, exceptions keep their text."""

from __future__ import annotations

import json
import logging

import pytest

import nmhw
from nmhw.logs import configure_logging
from nmhw.remote import CoreServer, HostedCores

SECRET = "secret-token-4f1d9a"


@pytest.fixture
def restore_loggers():
    names = ("nmhw", "l2l", "backends")
    saved = {
        n: (
            logging.getLogger(n).handlers[:],
            logging.getLogger(n).level,
            logging.getLogger(n).propagate,
        )
        for n in names
    }
    yield
    for n, (handlers, level, propagate) in saved.items():
        logger = logging.getLogger(n)
        logger.handlers[:], logger.level, logger.propagate = handlers, level, propagate


@pytest.mark.parametrize("as_json", [False, True], ids=["console", "json"])
def test_a_failed_request_logs_its_exception_but_not_the_token(
    as_json, capsys, monkeypatch, restore_loggers
):
    """Before: the console traceback showed the frames' locals (the token among them), and JSON
    logs dropped the exception."""
    configure_logging("info", json=as_json)
    server = CoreServer(HostedCores([nmhw.create_core("ideal")]), token=SECRET)

    def boom(*args, **kwargs):
        raise RuntimeError("boom in the core")

    monkeypatch.setattr(server.hosted, "execute", boom)
    header = json.dumps({"v": 2, "id": 1, "op": "status", "token": SECRET, "core": 0}).encode()
    reply = json.loads(bytes(server.handle([header])[0]))
    assert reply["error"]["code"] == "internal"
    err = capsys.readouterr().err
    assert SECRET not in err
    assert "RuntimeError: boom in the core" in err
    if as_json:
        records = [json.loads(line) for line in err.splitlines()]
        record = next(r for r in records if r["event"] == "request_failed")
        assert "boom in the core" in record["exception"]


def test_a_refused_header_logs_neither_the_header_nor_its_token(capsys, restore_loggers):
    """Before: the request_refused line quoted pydantic's repr of the header, token and all."""
    configure_logging("info", json=True)
    server = CoreServer(HostedCores([nmhw.create_core("ideal")]), token=SECRET)
    header = json.dumps({"v": 2, "op": "status", "token": SECRET, "core": 0}).encode()  # no id
    assert json.loads(bytes(server.handle([header])[0]))["error"]["code"] == "protocol"
    record = json.loads(capsys.readouterr().err.splitlines()[-1])
    assert record["event"] == "request_refused" and "id: field required" in record["reason"]
    assert SECRET[-6:] not in json.dumps(record)


def test_refused_handshakes_make_at_most_a_line_a_second(capsys, restore_loggers, monkeypatch):
    """Before: a line per refused handshake, 80 kB of log a second from a stranger in a loop."""
    from nmhw.remote import zap

    configure_logging("info", json=True)
    clock = iter([100.0, 100.1, 100.2, 101.3])
    monkeypatch.setattr(zap.time, "monotonic", lambda: next(clock))
    authenticator = zap.TokenAuthenticator(SECRET, curve=False)
    knock = [b"1.0", b"1", b"nmhw", b"10.0.0.9", b"", b"PLAIN", b"admin", b"wrong"]
    replies = [authenticator.reply(knock) for _ in range(4)]
    assert all(r[2] == b"400" for r in replies)
    records = [json.loads(line) for line in capsys.readouterr().err.splitlines()]
    assert [r["refused_since_last_line"] for r in records] == [1, 3]
