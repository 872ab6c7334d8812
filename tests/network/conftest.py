"""Lets the network tests import their helpers (delay_proxy, world_walker) by name."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
