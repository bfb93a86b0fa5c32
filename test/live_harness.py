"""The live-run helpers now live in the package (robust_backend/tools/live_run.py, also used by
`make demo` and benchmarks/node_latency.py); the tests import them from here."""
from robust_backend.tools.live_run import *  # noqa: F401,F403
from robust_backend.tools.live_run import CONFIG, FAST, ROOT, LiveRun, Recording, run_live  # noqa: F401
