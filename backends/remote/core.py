"""``remote``: a core hosted by ``nmhw serve``, used as if it were local.

Creating the core is the only thing that connects: it asks the server what it hosts and takes
the hosted core's shape, so ``describe()`` is the *server's* description (its backend, shape and
bit widths) and the deploy stack plans against the real device. The server owns the core's
state: ``state_dict()`` fetches it, ``load_state_dict()`` sends it, ``stats`` and ``time_s``
are read from it, and randomness comes from the server's cores: the client's ``seed`` reseeds
them only with ``fresh_session``, which starts the hosted core afresh with that seed. Inputs
are checked by the server's core; the client converts (and so checks) only what does not
travel as it is, so a float32 batch is not scanned twice.
"""

from __future__ import annotations

import re
import threading
import weakref
from collections import Counter
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from pydantic import Field, SecretStr, ValidationError, field_validator, model_validator

from backends.remote.connection import Connection
from nmhw import CoreConfig, CoreDescription, MVMCore, ProgramReport
from nmhw.core import Region, check_batch, check_gain, check_matrix, check_region
from nmhw.errors import ConfigError
from nmhw.remote.errors import ProtocolError
from nmhw.remote.keys import check_token, load_curve_keys, read_token_file
from nmhw.remote.protocol import Hello, vectors_that_fit

_URL = re.compile(r"^(?:tcp://)?(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.\-]+):(\d{1,5})$")


class RemoteConfig(CoreConfig):
    url: str = Field(description="HOST:PORT or tcp://HOST:PORT, as `nmhw serve` prints it")
    token: SecretStr | None = Field(None, description="the server's bearer token")
    token_file: Path | None = Field(
        None, description="a file holding the token instead (keeps it out of saved configs)"
    )
    core: int | None = Field(
        None,
        ge=0,
        description="index of the hosted core; None: the lowest one no other remote core "
        "of this process uses (so `deploy(..., cores=2)` gets two distinct cores)",
    )
    timeout_s: float = Field(
        10.0, gt=0, le=3600, description="wait for each reply at most this long"
    )
    retries: int = Field(
        3, ge=0, le=100, description="resends of idempotent requests after a timeout"
    )
    requests_in_flight: int = Field(
        4,
        ge=1,
        le=64,
        description="matvec_many keeps up to this many batches awaiting the server at once",
    )
    server_public_key_file: Path | None = Field(
        None, description="the server's CURVE public key file: encrypts the link (ZeroMQ's TLS)"
    )
    fresh_session: bool = Field(
        False,
        description="start on a fresh hosted core seeded with this core's seed (sent in "
        "hello): runs with the same seeds give the same figures however long the server has been "
        "up, as local cores of the hosted backend would; what the hosted core held is discarded",
    )

    @field_validator("url")
    @classmethod
    def _tcp_url(cls, url: str) -> str:
        m = _URL.match(url.strip())
        if m is None or not 1 <= int(m.group(2)) <= 65535:
            raise ValueError(
                f"url must be HOST:PORT or tcp://HOST:PORT (e.g. tcp://127.0.0.1:5555), got {url!r}"
            )
        return f"tcp://{m.group(1)}:{int(m.group(2))}"

    @model_validator(mode="after")
    def _one_token_source(self) -> RemoteConfig:
        if self.token is not None and self.token_file is not None:
            raise ValueError("give token or token_file, not both")
        return self

    def bearer_token(self) -> str | None:
        """The token to send, read from ``token_file`` when that is given."""
        if self.token_file is not None:
            return read_token_file(self.token_file)
        return None if self.token is None else check_token(self.token.get_secret_value())


class RemoteCore(MVMCore):
    """A core served by `nmhw serve`, reached over ZeroMQ (bearer token, optional CURVE)."""

    name = "remote"
    Config = RemoteConfig
    config: RemoteConfig

    def __init__(self, config: RemoteConfig | None = None, *, seed: int | None = None) -> None:
        super().__init__(config, seed=seed)
        config = self.config
        key_file = config.server_public_key_file
        connection = Connection(
            config.url,
            token=config.bearer_token(),
            timeout_s=config.timeout_s,
            retries=config.retries,
            server_public_key=None
            if key_file is None
            else load_curve_keys(key_file, secret=False)[0],
        )
        try:
            self.server = Hello.model_validate(connection.call("hello"))
            index = _claim(config.url, config.core, self.server.cores)
            try:
                self._description, config = self._fit(config, index, self.server)
                if config.fresh_session:
                    connection.call("hello", core=index, args={"seed": self.seed})
            except BaseException:
                _release(config.url, index)
                raise
        except BaseException:
            connection.close()
            raise
        connection.max_message_bytes = self.server.max_message_bytes
        self.config, self.connection = config, connection
        self._release = weakref.finalize(self, _release, config.url, index)

    @staticmethod
    def _fit(
        config: RemoteConfig, index: int, server: Hello
    ) -> tuple[CoreDescription, RemoteConfig]:
        """The hosted core's description, and ``config`` with its index and shape (refused if the
        shape asked for disagrees)."""
        given = server.descriptions[index] if index < len(server.descriptions) else {}
        # every field is required on the wire but devices_per_cell, which servers before it had
        # not sent (all theirs were 4): a description that omits bits must not pass as exact
        missing = sorted(set(CoreDescription.model_fields) - {"devices_per_cell"} - set(given))
        if missing:
            raise ProtocolError(
                f"{config.url} describes core {index} without {missing}: not an nmhw server of a "
                "compatible version"
            )
        try:
            d = CoreDescription.model_validate(given)
        except ValidationError as exc:
            raise ProtocolError(f"{config.url} describes core {index} badly: {exc}") from None
        for field in ("rows", "cols"):
            if field in config.model_fields_set and getattr(config, field) != getattr(d, field):
                raise ConfigError(
                    f"{field}={getattr(config, field)} was asked for, but core {index} at "
                    f"{config.url} has {getattr(d, field)}; leave rows/cols out to take the "
                    "server's"
                )
        return d, config.model_copy(update={"core": index, "rows": d.rows, "cols": d.cols})

    # ------------------------------------------------------------------ the server's core
    def _call(
        self, op: str, args: dict[str, Any] | None = None, arrays: tuple[Any, ...] = ()
    ) -> Any:
        return self.connection.call(op, core=self.config.core, args=args, arrays=arrays)

    def describe(self) -> CoreDescription:
        """The hosted core's description (backend, shape, bit widths), as the server reported it."""
        return self._description

    @property
    def time_s(self) -> float:
        return float(self._call("status")["time_s"])

    @property
    def stats(self) -> dict[str, float]:
        return dict(self._call("status")["stats"])

    @property
    def output_gain(self) -> torch.Tensor:
        return self._call("status")["output_gain"]

    def program(
        self, weights: Any, *, row: int = 0, col: int = 0, only_changed: bool = True
    ) -> ProgramReport:
        """Program a block on the server's core, which decides what changes (``only_changed``)."""
        w = check_matrix(weights, "weights")
        rows = check_region((row, row + w.shape[0]), self.config.rows, "rows")
        cols = check_region((col, col + w.shape[1]), self.config.cols, "cols")
        args = {"row": rows.start, "col": cols.start, "only_changed": bool(only_changed)}
        return ProgramReport.model_validate(self._call("program", args, (w,)))

    def read(self, *, rows: Region = None, cols: Region = None) -> torch.Tensor:
        rs = check_region(rows, self.config.rows, "rows")
        cs = check_region(cols, self.config.cols, "cols")
        return self._call("read", _span_args(rs, cs, self.shape))

    def matvec(self, x: Any, *, rows: Region = None, cols: Region = None) -> torch.Tensor:
        """``x @ W[rows, cols]`` on the server's core (see ``matvec_many``): one request, unless
        the batch must be split or converted first."""
        rs = check_region(rows, self.config.rows, "rows")
        cs = check_region(cols, self.config.cols, "cols")
        if _travels_as_is(x) and x.shape[0] <= self._chunk(x, cs):
            return self._call("matvec", _span_args(rs, cs, self.shape), (x,))
        return self.matvec_many((x,), rows=rs, cols=cs)[0]

    def matvec_many(
        self, xs: Iterable[Any], *, rows: Region = None, cols: Region = None
    ) -> list[torch.Tensor]:
        """Independent batches on the server's core, up to ``requests_in_flight`` on their way at
        once, so their round trips overlap. A 2-D float32 CPU tensor is sent as it is: the hosted
        core checks it (shape, NaN) and its errors arrive as the same exceptions, so it is not
        scanned twice; anything else is converted and checked here first. A batch larger than
        the server's message limit goes in chunks, which are joined. (On a core other clients use
        at the same time, the server may run them in another order; each gets its own result.)"""
        rs = check_region(rows, self.config.rows, "rows")
        cs = check_region(cols, self.config.cols, "cols")
        args = _span_args(rs, cs, self.shape)
        requests: list[tuple[dict[str, Any], tuple[torch.Tensor]]] = []
        batches = []  # per batch: its number of requests, whether it was one vector, its device
        for x in xs:
            x, squeeze, device = self._outgoing(x, rs)
            n, chunk = x.shape[0], self._chunk(x, cs)
            if n <= chunk:
                requests.append((args, (x,)))
            else:
                requests.extend((args, (x[i : i + chunk],)) for i in range(0, n, chunk))
            batches.append((max(1, -(-n // chunk)), squeeze, device))
        results = self.connection.call_many(
            "matvec", requests, core=self.config.core, window=self.config.requests_in_flight
        )
        out, i = [], 0
        for parts, squeeze, device in batches:
            y = results[i] if parts == 1 else torch.cat(results[i : i + parts])
            i += parts
            y = y[0] if squeeze else y
            out.append(y if device is None else y.to(device))
        return out

    def _chunk(self, x: torch.Tensor, cols: slice) -> int:
        """The most vectors of batch ``x`` that fit in one message, their results too."""
        floats = max(x.shape[1], cols.stop - cols.start)
        return max(1, vectors_that_fit(self.server.max_message_bytes, floats))

    def _outgoing(self, x: Any, rows: slice) -> tuple[torch.Tensor, bool, torch.device | None]:
        """The batch to send, whether it was one vector, and the device its result goes to (None:
        where it arrives, the CPU)."""
        if _travels_as_is(x):
            return x, False, None
        xt, squeeze = check_batch(x, rows)
        return xt.cpu(), squeeze, None if xt.device.type == "cpu" else xt.device

    def set_output_gain(self, gain: Any, *, cols: Region = None) -> None:
        """Set output gains on the server's core, checked here first (they are small)."""
        cs = check_region(cols, self.config.cols, "cols")
        g = check_gain(gain, cs)
        span = None if cs == slice(0, self.config.cols) else [cs.start, cs.stop]
        self._call("set_output_gain", {"cols": span}, (g.cpu().contiguous(),))

    def drift_correct(self) -> None:
        self._call("drift_correct")

    def advance_time(self, seconds: float) -> None:
        self._call("advance_time", {"seconds": float(seconds)})

    def state_dict(self) -> dict[str, Any]:
        """The hosted core's full state, fetched from the server (restorable into it or a local
        core)."""
        return self._call("state")

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore the hosted core from a state of its backend and config; the server checks it."""
        self._call("load_state", {"state": dict(state)})

    def close(self) -> None:
        """Close the connection; the server and its core keep running."""
        self.connection.close()
        self._release()

    def __repr__(self) -> str:
        d = self._description
        return (
            f"<RemoteCore core {self.config.core} at {self.config.url}: "
            f"{d.backend} {d.rows}x{d.cols}>"
        )


def _travels_as_is(x: Any) -> bool:
    """A 2-D float32 CPU tensor goes on the wire unconverted (the hosted core checks it)."""
    return (
        type(x) is torch.Tensor
        and x.dtype == torch.float32
        and x.dim() == 2
        and x.device.type == "cpu"
    )


def _span_args(rows: slice, cols: slice, shape: tuple[int, int]) -> dict[str, list[int] | None]:
    """The protocol's regions; a whole axis goes as null, which both ends handle with less work."""
    return {
        "rows": None if rows == slice(0, shape[0]) else [rows.start, rows.stop],
        "cols": None if cols == slice(0, shape[1]) else [cols.start, cols.stop],
    }


# Hosted cores in use by this process's remote cores, per URL (a multiset: explicit indices may
# be shared). Only `core=None` consults it, to pick a core nobody here uses yet.
_in_use: dict[str, Counter[int]] = {}
_in_use_lock = threading.Lock()


def _claim(url: str, core: int | None, n_cores: int) -> int:
    with _in_use_lock:
        used = _in_use.setdefault(url, Counter())
        if core is None:
            core = next((i for i in range(n_cores) if not used[i]), None)
            if core is None:
                raise ConfigError(
                    f"all {n_cores} core(s) at {url} are in use by remote cores of this process; "
                    "close one, pass core=INDEX to share one, or serve more (`nmhw serve --cores`)"
                )
        elif core >= n_cores:
            raise ConfigError(
                f"{url} hosts {n_cores} core(s), indices 0..{n_cores - 1}; "
                f"core={core} does not exist"
            )
        used[core] += 1
        return core


def _release(url: str, core: int) -> None:
    with _in_use_lock:
        used = _in_use.get(url)
        if used is not None and used[core] > 0:
            used[core] -= 1
