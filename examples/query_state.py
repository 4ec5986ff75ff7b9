"""Ask a kinestream box for its current state: latest angles, calibration, configuration, conventions.

Usage: python examples/query_state.py [ENDPOINT] [NAME]
(NAME: angles, angles/live, health, imu, calibration, config, conventions; default all)
"""

import json
import sys

from kinestream.zenoh_io import open_client

endpoint = sys.argv[1] if len(sys.argv) > 1 else "tcp/127.0.0.1:7447"
name = sys.argv[2] if len(sys.argv) > 2 else "**"
session = open_client([endpoint])
try:
    for reply in session.get(f"kinestream/*/state/{name}", timeout=2.0):
        if reply.ok is not None:
            print(reply.ok.key_expr, json.dumps(json.loads(reply.ok.payload.to_bytes()), indent=1)[:2000])
finally:
    session.close()
