"""The gateway's limits, shared by its app and its command line (which must not import fastapi for --help)."""

MAX_TASKS = 1000  # kept in the task table; the oldest finished ones are forgotten first
POST_RATE_PER_S, POST_BURST = 5.0, 20  # per-token token bucket on POST
MAX_BODY_BYTES = 64 * 1024
