"""Job lease limits, one place for the service (:mod:`server.jobs`) and its workers
(:mod:`trainer.worker`, a client that must not import the database layer)."""

from __future__ import annotations

__all__ = ["LEASE_RANGE_S"]

#: Shortest and longest lease (seconds) a worker may ask for when it claims a job or beats.
LEASE_RANGE_S = (5.0, 3600.0)
