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
