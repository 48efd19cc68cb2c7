"""The replay server's storage: D1 and D2 tables, their rate limiter, and snapshots.

One import for the server: the tables live in `d1` and `d2`, sampling in `sampling`, the
limiter in `rate_limiter`, snapshots in `snapshot`. Everything here is plain numpy in one
process; the server adds the transport and the locking.
"""

from hdqn.replay_server.d1 import D1Table
from hdqn.replay_server.d2 import D2Table
from hdqn.replay_server.rate_limiter import RateLimiter
from hdqn.replay_server.snapshot import load_snapshot, save_snapshot

__all__ = ["D1Table", "D2Table", "RateLimiter", "load_snapshot", "save_snapshot"]
