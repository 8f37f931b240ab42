"""A record of a trial, and a plain zenoh peer a run connects to."""

from __future__ import annotations

import json

import numpy as np
import zenoh

from runtime.trial import DesiredPath, Plan, Record
from tests.helpers.zenoh_sessions import (
    loopback,
)


def make_record(ticks: int = 1001, trial: int = 0) -> Record:
    t = np.linspace(0.0, (ticks - 1) * 1e-3, ticks)
    q = np.c_[np.sin(2 * t), np.cos(3 * t)]
    plan = Plan(trial, t, q.copy(), np.zeros_like(q), np.zeros_like(q), np.zeros(2), np.zeros(2))
    return Record.allocate(plan, DesiredPath(t, q, np.zeros_like(q), np.zeros_like(q)))


def listening_plain_session(port: int) -> zenoh.Session:
    """A plain zenoh peer listening on 127.0.0.1:``port`` (the run connects to it)."""
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("listen/endpoints", json.dumps([loopback(port)]))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    return zenoh.open(config)
