"""Status over Zenoh: the daemon's publisher, ``malc monitor``, and replay republishing.

See ``runtime.status.session`` for the topology (one listen port per arm, loopback by default)
and ``runtime.status.publisher`` for the keys and payloads.
"""

from runtime.status.publisher import STATES, NullStatus, StatusPublisher, open_status

__all__ = ["STATES", "NullStatus", "StatusPublisher", "open_status"]
