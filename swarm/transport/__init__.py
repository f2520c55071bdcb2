"""Transport seam: see :mod:`swarm.transport.base`.

Re-exports the Protocol and both backends.  Importing this package does not
import Zenoh; :class:`ZenohTransport` imports it when the first one is made.
"""

from swarm.transport.base import (
    Closeable,
    Deferred,
    Inbox,
    LazyGet,
    LivelinessCallback,
    PendingReplies,
    QueryHandler,
    SampleCallback,
    Transport,
)
from swarm.transport.memory import (
    MemoryBus,
    MemoryTransport,
    key_expr_intersects,
    validate_key_expr,
    validate_run,
)
from swarm.transport.zenoh_backend import (
    ZENOH_RUNTIME,
    ZenohTransport,
    apply_zenoh_runtime_env,
    free_tcp_endpoint,
    zenoh_runtime_env,
)

__all__ = [
    "Closeable",
    "Deferred",
    "Inbox",
    "LazyGet",
    "LivelinessCallback",
    "MemoryBus",
    "MemoryTransport",
    "PendingReplies",
    "QueryHandler",
    "SampleCallback",
    "Transport",
    "ZENOH_RUNTIME",
    "ZenohTransport",
    "apply_zenoh_runtime_env",
    "free_tcp_endpoint",
    "key_expr_intersects",
    "validate_key_expr",
    "validate_run",
    "zenoh_runtime_env",
]
