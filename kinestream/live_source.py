"""Live source: box configuration → serial ports → parsers → time alignment → ImuSample stream.

:class:`LiveSource` has the interface of the recording sources (an iterator of
:class:`~kinestream.records.ImuSample` merged in output-time order, ``segments``, ``stats``,
``close()``). It reads the configured ports with one :class:`~kinestream.drivers.serial_port.PortReader`
(one selector thread, per-port reconnect with back-off; Xbus devices are configured on every open by
:func:`~kinestream.drivers.xbus_device.configure_hook`) and decodes, aligns and reorders exactly as
a capture replay does: it reuses :class:`~kinestream.sources.CaptureSource`'s machinery, with the
reader's chunks in place of the capture's records.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator

from kinestream.config import BoxConfig
from kinestream.drivers.serial_port import PortReader, PortSpec
from kinestream.drivers.timealign import AlignParams
from kinestream.drivers.xbus_device import configure_hook
from kinestream.sources import CaptureSource, PortSet, TimeMerger

log = logging.getLogger(__name__)


class LiveSource(CaptureSource):
    """Samples from the box's serial ports, aligned to the pelvis clock.

    Args:
        config: the box configuration (ports, segments, Xbus rates).
        stop: event that ends the iteration (e.g. set by a signal handler); the iterator also
            returns now and then while ports are silent so the caller can check it.
        reorder_s: reorder buffer depth in output time, s.
        align: time-alignment tuning.
        configure: run the Xbus configuration conversation on each open.
        poll_s: how long one wait for data may block, s.
    """

    def __init__(self, config: BoxConfig, stop: threading.Event | None = None, reorder_s: float = 0.05,
                 align: AlignParams | None = None, configure: bool = True, poll_s: float = 0.2,
                 max_hold_s: float = 3.0) -> None:
        self.path = config.source
        self.config = config
        ports = config.manifest_ports()
        self.manifest = {"ports": ports, "box_id": config.box_id}
        rates = [pc.output_rate_hz for pc in config.ports if pc.protocol == "xbus" and pc.output_rate_hz]
        self.portset = PortSet(ports, reference="pelvis", align=align,
                               rate_hz=float(rates[0]) if rates else 200.0, where=str(config.source))
        self.segments = self.portset.segments
        self.aligner = self.portset.aligner
        self._merger = TimeMerger(reorder_s, max_hold_s)
        self._ready = []
        self._ready_pos = 0
        self._done = False
        self._stop = stop if stop is not None else threading.Event()
        self._poll_s = float(poll_s)
        specs = [PortSpec(pc.name, pc.path, pc.baud) for pc in config.ports]
        self._configure = configure
        self.reader = PortReader(specs, on_open=configure_hook(config.ports) if configure else None)
        self.reader.start()
        self._records = self._chunks()

    def _chunks(self) -> Iterator:
        ports = self.portset._ports
        wakeups = dict.fromkeys(ports, 0)
        xbus = {i: p.decoder for i, p in ports.items() if p.protocol == "xbus" and self._configure}
        while not self._stop.is_set():
            chunk = self.reader.get(self._poll_s)
            if chunk is not None:
                yield chunk
            for i, dec in xbus.items():  # a WakeUp while measuring: the device restarted
                if dec.stats.wakeups != wakeups[i]:
                    wakeups[i] = dec.stats.wakeups
                    self.reader.reopen(i, "device restarted (WakeUp); configuring it again")

    def __next__(self):
        if self._stop.is_set():
            raise StopIteration
        return super().__next__()

    @property
    def truncated_bytes(self) -> int:
        return 0

    @property
    def stats(self) -> dict[str, dict]:
        out = super().stats
        status = {st.index: st for st in self.reader.status()}
        for d in out.values():
            st = status.get(d.get("port"))
            if st is not None:
                d["connected"] = st.connected
                d["reconnects"] = st.reconnects
                d["last_error"] = st.last_error
        return out

    def close(self) -> None:
        self._stop.set()
        super().close()
        self.reader.stop()
