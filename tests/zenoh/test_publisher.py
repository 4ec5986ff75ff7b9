"""BoxPublisher in one process: bounded queue, no work without subscribers, utc mapping, close."""

from __future__ import annotations

import json
import time

import numpy as np
import zenoh

from kinestream.records import JointAngles
from kinestream.zenoh_io import BoxPublisher, ZenohSettings, parse_utc


def _a(i: int, stage: str = "refined") -> JointAngles:
    return JointAngles(t_s=i * 0.01, angles_deg=np.full(18, float(i)), stage=stage)


def test_queue_is_bounded_and_drops_oldest_when_the_worker_cannot_keep_up():
    # not opened: no worker drains the queue, as if the network thread were stuck
    pub = BoxPublisher(ZenohSettings(queue_size=16), "box1")
    for i in range(40):
        pub.publish_angles(_a(i))
    st = pub.stats
    assert (st.queue_depth, st.dropped, st.queue_capacity) == (16, 24, 16)
    assert [item[1].t_s for item in pub._queue] == [i * 0.01 for i in range(24, 40)]
    assert [item[2] for item in pub._queue] == list(range(25, 41))  # seq counts dropped ones too


def test_nothing_is_serialised_without_subscribers_and_latest_is_queryable(endpoint, sessions):
    with BoxPublisher(ZenohSettings(listen=[endpoint], binary_angles=True), "box1") as pub:
        for i in range(50):
            pub.publish_angles(_a(i))
        deadline = time.monotonic() + 3
        while pub.stats.skipped < 100 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert pub.stats.published == 0 and pub.stats.skipped == 100  # JSON + packed, none sent
        c = sessions.client([endpoint])
        replies = list(c.get("kinestream/box1/state/angles", timeout=2))
        doc = json.loads(replies[0].ok.payload.to_bytes())
        assert doc["seq"] == 50 and doc["angles_deg"]["hip_flexion_r"] == 49.0
        assert list(c.get("kinestream/box1/state/angles/live", timeout=1)) == []  # no live angles yet


def test_utc_mapping_and_health_counters(endpoint, sessions):
    t0 = 1_800_000_000.0
    with BoxPublisher(ZenohSettings(listen=[endpoint]), "box1", utc_of=lambda t: t0 + t) as pub:
        c = sessions.client([endpoint])
        sub = c.declare_subscriber("kinestream/box1/**", zenoh.handlers.FifoChannel(100))
        time.sleep(0.2)
        pub.publish_angles(_a(250, "live"))
        pub.publish_imu_status("nose", {"connected": True})  # unknown segment: counted, not raised
        time.sleep(0.2)
        pub.publish_health({"uptime_s": 3.0, "schema": "spoofed", "calibration": "none"})
        time.sleep(0.3)
        got = {}
        while (s := sub.try_recv()) is not None:
            got[str(s.key_expr)] = json.loads(s.payload.to_bytes())
    live = got["kinestream/box1/angles/live"]
    assert abs(parse_utc(live["utc"]) - (t0 + 2.5)) < 1e-3
    health = got["kinestream/box1/health"]
    assert health["schema"] == "kinestream-health/1" and health["uptime_s"] == 3.0
    assert health["zenoh"]["published"] == 1 and health["zenoh"]["errors"] == 1
    assert pub.stats.errors == 1


def test_close_withdraws_the_token_and_frees_the_endpoint(endpoint, sessions):
    with BoxPublisher(ZenohSettings(listen=[endpoint]), "box1"):
        pass
    # the same endpoint can be taken again at once: the first session is really closed
    with BoxPublisher(ZenohSettings(listen=[endpoint]), "box2"):
        c = sessions.client([endpoint])
        alive = [str(r.ok.key_expr) for r in c.liveliness().get("kinestream/*/alive", timeout=1)]
    assert alive == ["kinestream/box2/alive"]
