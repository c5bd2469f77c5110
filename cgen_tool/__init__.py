"""cgen-tool: hand-object and hand-hand interactions on demand, with the ContactGen method."""

import os

# OpenMP threads that spin while they wait turn a busy laptop (a DCC app, a render, a second
# job) into a crawl: 20 grasps took 131 s instead of 24 s on two shared cores. Sleeping
# waits cost little when the cores are free. Set before torch starts its thread pool.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
