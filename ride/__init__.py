"""RIDE: relocalization-informed dense metric depth from a 3D Gaussian Splatting map.

The core library. It never imports torch, ``service``, ``models`` or ``export`` at import time
(ARCHITECTURE.md §2; checked by tests/test_layering.py).
"""

__version__ = "0.1.0"
# the wire API this package serves: proto package ride.v1, HTTP /v1 (tests/test_cli.py checks the proto)
API_VERSION = "ride.v1"
