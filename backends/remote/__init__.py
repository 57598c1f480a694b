"""``remote``: the client of ``nmhw serve`` — a hosted core behind the network, as an
``MVMCore``."""

from backends.remote.core import RemoteConfig, RemoteCore
from nmhw import hookimpl

__all__ = ["RemoteConfig", "RemoteCore"]


@hookimpl
def nmhw_register_backends():
    return [RemoteCore]
