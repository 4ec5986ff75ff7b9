"""``kinestream record`` and ``kinestream replay``: live ports to a capture, a capture to ptys."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import typer
from rich.console import Console
from rich.live import Live
from rich.text import Text

from kinestream.config import load_config
from kinestream.record import Recorder, RecordStats
from kinestream.replay import Drop, Replayer, ReplayError, ReplayPortStatus, Unplug


def _stop_on_signals(stop: threading.Event) -> dict:
    """Ctrl-C and SIGTERM set ``stop``; returns the previous handlers."""
    previous = {}

    def handler(signum, frame):  # noqa: ARG001 - signal handler signature
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    return previous


def _restore(previous: dict) -> None:
    for sig, h in previous.items():
        signal.signal(sig, h)


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 100_000 else f"{n / 1e3:.1f} kB"


def format_record_line(st: RecordStats) -> Text:
    """One progress line: elapsed, bytes, samples per port (red when disconnected), errors."""
    line = Text(f"rec {st.elapsed_s:6.1f} s  {_mb(sum(p.bytes for p in st.ports)):>9}  ")
    errors = 0
    for p in st.ports:
        style = "green" if p.port.connected else "bold red"
        line.append(f"{p.name} {p.samples}", style=style)
        if p.errors:
            line.append(f"!{p.errors}", style="yellow")
        line.append("  ")
        errors += p.errors + (1 if p.dropped_bytes else 0)
    line.append(f"errors {errors}", style="yellow" if errors else "")
    if st.write_errors:
        line.append(f"  WRITE FAILED x{st.write_errors}: {st.last_write_error} "
                    f"({st.records_lost} records lost)", style="bold red")
    return line


def _parse_fault(text: str, kind: str) -> tuple[str | int, float, float]:
    parts = text.split(":")
    if len(parts) != 3:
        unit, example = ("SECONDS", "2") if kind == "unplug" else ("BYTES", "100")
        raise ReplayError(f"--{kind} {text!r}: expected PORT:AT_S:{unit}, e.g. --{kind} thigh_r:2:{example}")
    name, at, amount = parts
    port: str | int = int(name) if name.isdigit() else name
    try:
        return port, float(at), float(amount)
    except ValueError:
        raise ReplayError(f"--{kind} {text!r}: AT_S and the amount must be numbers") from None


def format_replay_line(status: list[ReplayPortStatus], elapsed_s: float) -> Text:
    line = Text(f"replay {elapsed_s:6.1f} s  ")
    for s in status:
        style = {"streaming": "green", "done": "blue", "unplugged": "bold red"}.get(s.state, "yellow")
        line.append(f"{s.name} {s.state} {_mb(s.bytes_sent)}", style=style)
        if s.loops:
            line.append(f" loop{s.loops}")
        line.append("  ")
    return line


def register(app: typer.Typer) -> None:
    @app.command()
    def record(
        config: Path = typer.Argument(..., help="Box configuration (TOML), e.g. deploy/example.toml."),
        output: Path = typer.Option(..., "-o", "--output", help="Capture file to create (.kcap)."),
        duration: float = typer.Option(None, "--duration", help="Stop after this many seconds."),
        no_configure: bool = typer.Option(False, "--no-configure",
                                          help="Do not configure Xbus devices; record every byte as is."),
        connect_timeout: float = typer.Option(5.0, help="Wait this long for all ports before starting (s)."),
    ) -> None:
        """Record the box's serial ports byte-exactly into a .kcap capture.

        Xbus devices are configured first (WakeUp ack, GoToConfig, ReqDID, SetOutputConfiguration,
        GoToMeasurement) and only their measurement stream is recorded. Unplugged ports are retried.
        Ctrl-C or SIGTERM stops cleanly and flushes the file.

        Example: kinestream record deploy/example.toml -o session.kcap --duration 60
        """
        box = load_config(config)
        recorder = Recorder(box, output, configure=not no_configure, connect_timeout_s=connect_timeout)
        stop = threading.Event()
        previous = _stop_on_signals(stop)
        console = Console(stderr=True)
        try:
            with Live(Text("rec starting"), console=console, refresh_per_second=4, transient=False) as live:
                final = recorder.run(stop=stop, duration_s=duration,
                                     progress=lambda st: live.update(format_record_line(st)))
        finally:
            _restore(previous)
        samples = sum(p.samples for p in final.ports)
        typer.echo(f"wrote {final.path}: {final.records} records, "
                   f"{_mb(sum(p.bytes for p in final.ports))}, {samples} samples in {final.elapsed_s:.1f} s")
        if final.write_errors:
            typer.echo(f"warning: {final.write_errors} writes to {final.path} failed "
                       f"({final.last_write_error}); {final.records_lost} records are missing", err=True)

    @app.command()
    def replay(
        capture: Path = typer.Argument(..., help="Capture file (.kcap) to replay."),
        pty: Path = typer.Option(..., "--pty", help="Folder for the pty symlinks (DIR/<segment or hub>)."),
        speed: float = typer.Option(1.0, "--speed", help="Playback speed factor."),
        loop: bool = typer.Option(False, "--loop", help="Start again at the end (device counters jump)."),
        start: float = typer.Option(0.0, "--start", help="Skip this many seconds of the capture."),
        duration: float = typer.Option(None, "--duration", help="Play only this many seconds."),
        unplug: list[str] = typer.Option(None, "--unplug",
                                         help="Fault PORT:AT_S:SECONDS, e.g. thigh_r:2:2 (repeatable)."),
        drop: list[str] = typer.Option(None, "--drop", help="Fault PORT:AT_S:BYTES (repeatable)."),
        wakeup_timeout: float = typer.Option(0.5, help="Xbus: stream after this long if the host ignores "
                                                       "WakeUp (s)."),
    ) -> None:
        """Recreate the capture's ports as pseudo-terminals and play them with the recorded timing.

        Xbus ports play the device side of the configuration conversation; streaming starts after
        the host's GoToMeasurement (or once opened, if the host never talks).

        Example: kinestream replay ../shared/recordings/s01-treadmill/recording.kcap --pty /tmp/kpty
        """
        unplugs = [Unplug(p, at, dur) for p, at, dur in (_parse_fault(u, "unplug") for u in unplug or [])]
        drops = [Drop(p, at, int(n)) for p, at, n in (_parse_fault(d, "drop") for d in drop or [])]
        player = Replayer(capture, pty, speed=speed, loop=loop, start_s=start, duration_s=duration,
                          unplug=unplugs, drop=drops, wakeup_timeout_s=wakeup_timeout)
        stop = threading.Event()
        previous = _stop_on_signals(stop)
        console = Console(stderr=True)
        try:
            player.start()
            for name, link in player.links.items():
                typer.echo(f"{name}: {link}")
            t0 = time.monotonic()
            with Live(Text("replay starting"), console=console, refresh_per_second=4) as live:
                while not stop.is_set():
                    if player.wait(0.25):
                        break
                    live.update(format_replay_line(player.status(), time.monotonic() - t0))
                live.update(format_replay_line(player.status(), time.monotonic() - t0))
        finally:
            player.stop()
            _restore(previous)
        if player.errors:
            raise ReplayError("; ".join(player.errors))
