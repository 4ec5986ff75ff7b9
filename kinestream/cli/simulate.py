"""``kinestream simulate``: write a synthetic seven-IMU recording with ground truth."""

from __future__ import annotations

import enum
import time
from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

_DEFAULT_DURATION_S = {"treadmill": 60.0, "home": 120.0, "calibration": 85.0}


class Kind(enum.StrEnum):
    treadmill = "treadmill"
    home = "home"
    calibration = "calibration"


class Protocol(enum.StrEnum):
    xbus = "xbus"
    khub = "khub"


def register(app: typer.Typer) -> None:
    @app.command()
    def simulate(
        kind: Kind = typer.Argument(..., help="Motion: treadmill or home walking, or the calibration task."),
        outdir: Path = typer.Argument(..., help="Folder to write recording.kcap, truth.csv, meta.json, "
                                                "truth_imu.npz into."),
        duration: float = typer.Option(None, "--duration", help="Length, s (default: treadmill 60, home 120, "
                                                                 "calibration 85)."),
        seed: int = typer.Option(0, "--seed", help="Motion, clock and noise seed."),
        subject_seed: int = typer.Option(None, "--subject-seed",
                                         help="Subject (anthropometry, mounting) seed; default --seed."),
        protocol: Protocol = typer.Option(Protocol.xbus, "--protocol",
                                          help="xbus: one port per IMU; khub: all IMUs on one hub port."),
        rate: float = typer.Option(200.0, "--rate", help="Sample rate of every IMU, Hz (60-400)."),
        faults: str = typer.Option("none", "--faults",
                                   help="Wire faults: none, all, or a comma list of garbage, bitflips, "
                                        "drops, silence, each optionally =VALUE (e.g. garbage=2,silence=5)."),
        noise: bool = typer.Option(True, "--noise/--no-noise", help="Sensor bias, scale error and noise."),
        soft_tissue: bool = typer.Option(True, "--soft-tissue/--no-soft-tissue",
                                         help="Soft-tissue motion of the sensors."),
        float64: bool = typer.Option(False, "--float64", help="Xbus samples as float64 instead of float32."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing recording in OUTDIR."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar and no summary."),
    ) -> None:
        """Simulate seven IMUs on a random subject and write a recording folder with ground truth.

        The same arguments always give byte-identical files. Example:
        kinestream simulate treadmill demo/ --duration 30 --seed 1
        """
        from kinestream.sim import FaultSpec, write_recording
        from kinestream.sim import simulate as run_simulation
        from kinestream.sim.recording import check_outdir

        spec = FaultSpec.parse(faults)
        check_outdir(outdir, overwrite)
        dur = _DEFAULT_DURATION_S[kind.value] if duration is None else duration
        t0 = time.monotonic()
        show = not quiet and dur >= 30.0
        console = Console(stderr=True)
        columns = (TextColumn("{task.description:<18}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                   TimeElapsedColumn())
        with Progress(*columns, console=console, transient=True, disable=not show) as bar:
            task = bar.add_task("simulate", total=1.0)

            def sim_progress(f: float, label: str) -> None:
                bar.update(task, completed=0.5 * f, description=label)

            def write_progress(f: float, label: str) -> None:
                bar.update(task, completed=0.5 + 0.5 * f, description=label)

            result = run_simulation(kind.value, dur, seed=seed, subject_seed=subject_seed, rate_hz=rate,
                                    noise=noise, soft_tissue=soft_tissue, protocol=protocol.value,
                                    progress=sim_progress)
            out = write_recording(result, outdir, faults=spec, float64=float64, overwrite=overwrite,
                                  progress=write_progress)
        if not quiet:
            ports = 7 if protocol is Protocol.xbus else 1
            typer.echo(
                f"wrote {out}: {kind.value} {dur:g} s at {rate:g} Hz, subject {result.subject_seed}, "
                f"seed {seed}, {protocol.value} ({ports} port{'s' if ports > 1 else ''})"
                f"{', faults ' + faults if spec.any else ''} in {time.monotonic() - t0:.1f} s"
            )
