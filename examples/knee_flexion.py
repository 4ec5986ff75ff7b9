"""Print both knee flexion angles (degrees) from a kinestream box, as they arrive.

Usage: python examples/knee_flexion.py [ENDPOINT]   (default tcp/127.0.0.1:7447, the box's router)
"""

import json
import queue
import sys

from kinestream.zenoh_io import open_client

endpoint = sys.argv[1] if len(sys.argv) > 1 else "tcp/127.0.0.1:7447"
session = open_client([endpoint])  # a Zenoh client, multicast scouting off
try:
    arrived: queue.Queue = queue.Queue()  # filled on Zenoh's thread, read here
    subscriber = session.declare_subscriber("kinestream/*/angles/live",  # keep it referenced while in use
                                            lambda sample: arrived.put(sample.payload.to_bytes()))
    while True:  # Ctrl-C to stop (also while the box is silent: the wait below wakes twice a second)
        try:
            msg = json.loads(arrived.get(timeout=0.5))
        except queue.Empty:
            continue
        angles = msg["angles_deg"]  # degrees, conventions.md names and signs; None = not estimated
        right, left = angles["knee_flexion_r"], angles["knee_flexion_l"]
        print(f"{msg['box']} t={msg['time_s']:8.2f} s  knee flexion R {right}  L {left}", flush=True)
except KeyboardInterrupt:
    pass
finally:
    session.close()  # always close: an open session (its callback thread) can hang interpreter exit
