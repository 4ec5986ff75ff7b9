"""``kinestream run SOURCE``: live ports or a recording → joint angles, continuously.

SOURCE is a box configuration (``.toml``: live serial ports) or a recording (``.kcap``/``.h5``,
replayed through the same code; ``--speed 1.0`` paces it in real time). The refined stream goes to
the angle CSV (flushed every second); both stages, health and calibration go over Zenoh unless
``--no-zenoh``. Ctrl-C / SIGTERM stop cleanly: the smoother window is flushed as refined angles,
the file is closed and the estimator state persisted.
"""

from __future__ import annotations

import logging
import signal
import threading
from pathlib import Path

import typer

from kinestream.errors import ConfigError, KinestreamError

log = logging.getLogger(__name__)


def _open_source(source: Path, speed: float | None, stop: threading.Event):
    if source.suffix.lower() == ".toml":
        from kinestream.config import load_config
        from kinestream.live_source import LiveSource

        cfg = load_config(source)
        if cfg.missing_segments:
            raise ConfigError(f"{source}: no IMU configured for {', '.join(cfg.missing_segments)}; "
                              "the body model needs all seven")
        return LiveSource(cfg, stop=stop), cfg
    if source.suffix.lower() == ".mat":
        from kinestream.qmt_import import open_qmt

        src = open_qmt(source)
    else:
        from kinestream.sources import open_recording

        src = open_recording(source)
    if speed is None:
        return src, None
    return _Paced(src, speed), None


class _Paced:
    """A paced view of a source that keeps its ``stats`` and ``close``."""

    def __init__(self, src, speed: float) -> None:
        from kinestream.pacing import paced

        self.src = src
        self._it = paced(src, speed)

    def __iter__(self):
        return self._it

    @property
    def stats(self):
        return self.src.stats

    def close(self) -> None:
        self.src.close()


def streaming_options(cfg, lag_s: float | None, **settings):
    """Streaming options of a run: the box configuration's ``[estimator]`` lag and keyframe rate
    (``cfg`` None for a recording), ``lag_s`` (``--lag-s``) over the configured lag, then
    ``settings`` (None: the estimator's default). Raises ValueError for an inconsistent combination
    (names the setting)."""
    from kinestream.estimator.streaming import StreamingOptions

    tuning = {}
    if cfg is not None:
        tuning = {"lag_s": cfg.estimator.lag_s, "keyframe_rate_hz": cfg.estimator.keyframe_rate_hz}
    if lag_s is not None:
        tuning["lag_s"] = lag_s
    return StreamingOptions(**tuning, **{k: v for k, v in settings.items() if v is not None})


def _configuration_doc(source: Path, cfg, calibration: Path | None, opts) -> dict:
    """What the box runs with, answered under ``config`` by the Zenoh ``state/config`` query (the
    publisher adds the box id and the Zenoh settings)."""
    from dataclasses import asdict

    return {
        "source": str(source),
        "ports": cfg.manifest_ports() if cfg is not None else None,
        "calibration_file": None if calibration is None else str(calibration),
        "streaming": asdict(opts),
    }


def run_command(
    source: Path = typer.Argument(..., help="Box configuration (.toml) or recording (.kcap, .h5, qmt .mat)."),
    calibration: Path | None = typer.Option(None, "--calibration", "-c",
                                            help="Calibration file (JSON); without it: self-calibrate."),
    output: Path | None = typer.Option(None, "--output", "-o", help="Angle CSV of the refined stream."),
    speed: str = typer.Option("max", "--speed", help="Replay speed: 'max' or a factor of real time."),
    no_zenoh: bool = typer.Option(False, "--no-zenoh", help="Do not publish over Zenoh."),
    zenoh_listen: list[str] = typer.Option([], "--zenoh-listen", help="Zenoh endpoint to listen on."),
    zenoh_connect: list[str] = typer.Option([], "--zenoh-connect", help="Zenoh endpoint to connect to."),
    state_dir: Path | None = typer.Option(None, "--state-dir",
                                          help="Folder of the persisted estimator state (resume)."),
    box_id: str = typer.Option("box01", "--box-id", help="Box id for Zenoh keys (recordings)."),
    selfcal_s: float | None = typer.Option(
        None, "--selfcal-s", help="Self-calibration batch length, s (default: the estimator's, "
                                  "StreamingOptions.selfcal_s)."),
    init_s: float | None = typer.Option(
        None, "--init-s", help="Warm-up with a calibration or saved state (headings refined by batch "
                               "LM), s (default: StreamingOptions.init_s); unrefined, the alignment "
                               "uses its last 5 s."),
    lag_s: float | None = typer.Option(None, "--lag-s",
                                       help="Fixed-lag window, s (default: the configuration's, else 4)."),
    hip_drift: bool = typer.Option(True, "--hip-drift/--no-hip-drift",
                                   help="Streaming hip I/E drift detector + soft factor."),
    warmup_refine: bool = typer.Option(
        True, "--warmup-refine/--no-warmup-refine",
        help="Refine the warm-up by the offline solve's batch LM before streaming (angles start one "
             "warm-up length later; without it they start sooner but less accurate)."),
) -> None:
    """Estimate joint angles from live ports or a recording, continuously."""
    from kinestream.estimator.streaming import StreamingEstimator, statics_from_doc
    from kinestream.listeners import CsvListener, ZenohListener
    from kinestream.pacing import parse_speed
    from kinestream.pipeline import Pipeline
    from kinestream.records import CalibrationState
    from kinestream.state_store import StateStore

    try:
        sp = parse_speed(speed)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--speed") from None
    if not source.exists():
        raise KinestreamError(f"{source}: no such file; pass a box configuration (.toml) or a recording")
    stop = threading.Event()
    src, cfg = _open_source(source, sp, stop)
    if cfg is not None:
        box_id = cfg.box_id
        if output is None and cfg.output.csv is not None:
            output = cfg.output.csv
        if calibration is None and cfg.estimator.calibration is not None:
            calibration = cfg.estimator.calibration
        if state_dir is None:
            state_dir = cfg.estimator.state_dir
    store = StateStore(state_dir) if state_dir is not None else None
    try:
        opts = streaming_options(cfg, lag_s, selfcal_s=selfcal_s, init_s=init_s, hip_drift=hip_drift,
                                 warmup_refine=warmup_refine, realtime=cfg is not None or sp is not None)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--lag-s") from None
    statics, foot, cal_state = None, None, CalibrationState.CALIBRATED
    saved = store.load() if store is not None else None
    if calibration is not None:
        from kinestream.estimator.calibration import load_calibration

        statics = load_calibration(calibration).statics
        if saved is not None:
            log.info("a calibration file was given: the saved state in %s is not used", store.path)
    elif saved is not None:
        try:
            statics, foot, cal_state = statics_from_doc(saved)
            log.info("resuming from %s (%s)", store.path, cal_state.value)
        except (KeyError, TypeError, ValueError) as exc:
            log.warning("%s: saved state unusable (%s); self-calibrating", store.path, exc)
    est = StreamingEstimator(opts, statics, cal_state, foot)
    listeners = []
    if output is not None:
        csv = CsvListener(output)
        listeners.append(csv)
        log.info("writing refined angles to %s", csv.path)
    if not no_zenoh:
        from kinestream.zenoh_io import BoxPublisher, ZenohSettings

        settings = ZenohSettings.from_table(cfg.zenoh_table if cfg is not None else {}, box_id)
        settings = settings.with_overrides(zenoh_listen or None, zenoh_connect or None)
        pub = BoxPublisher(settings, box_id)
        pub.open()
        pub.set_configuration(_configuration_doc(source, cfg, calibration, opts))
        listeners.append(ZenohListener(pub))
    pipe = Pipeline(src, est, listeners, state_store=store, stop=stop)

    def _on_signal(signum, frame):
        log.info("signal %d: stopping", signum)
        stop.set()

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        st = pipe.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    lat = st.latency_ms
    typer.echo(f"{st.samples} samples, {st.data_s:.1f} s of data in {st.wall_s:.1f} s; "
               f"{st.refined} refined / {st.live} live angle records; calibration {st.calibration}; "
               f"real-time factor {st.rtf():.3f} (" + ", ".join(f"{s} {st.rtf(s):.3f}" for s in st.stage_s)
               + f"); live latency p50 {lat.get('live_p50')} ms, p95 {lat.get('live_p95')} ms"
               + ("; stopped on request" if st.stopped else ""), err=True)


def register(app: typer.Typer) -> None:
    app.command("run")(run_command)
