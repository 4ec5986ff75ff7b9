"""``kinestream demo``: the main job end to end on a freshly simulated subject.

It runs the same sub-commands a user would, in process, and prints each command line:
simulate a calibration task and a walk of one subject, calibrate on the first, stream the second
through ``kinestream run`` (replay at full speed, no Zenoh), and evaluate against the truth.
"""

from __future__ import annotations

import shlex
import time
from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def demo(
        outdir: Path = typer.Argument(Path("out/demo"), help="Folder for recordings and results."),
        walk: str = typer.Option("treadmill", help="Walking task: treadmill or home."),
        walk_s: float = typer.Option(40.0, help="Duration of the walk, s."),
        calibration_s: float = typer.Option(60.0, help="Duration of the calibration task, s."),
        subject_seed: int = typer.Option(7, help="Seed of the simulated subject (anthropometry, mounts)."),
    ) -> None:
        """Simulate a subject, calibrate, stream a walk through the pipeline and score it.

        Example: kinestream demo out/demo --walk home --walk-s 60
        """
        if walk not in ("treadmill", "home"):
            raise typer.BadParameter("choose treadmill or home", param_hint="--walk")
        cal_dir, walk_dir = outdir / "calibration", outdir / walk
        calib, angles = outdir / "calib.json", outdir / f"{walk}_angles.csv"
        for stale in (calib, angles):
            stale.unlink(missing_ok=True)  # results of an earlier demo run in the same folder
        steps = [
            ["simulate", "calibration", str(cal_dir), "--duration", f"{calibration_s:g}",
             "--seed", "1", "--subject-seed", str(subject_seed), "--overwrite", "-q"],
            ["simulate", walk, str(walk_dir), "--duration", f"{walk_s:g}",
             "--seed", "2", "--subject-seed", str(subject_seed), "--overwrite", "-q"],
            ["calibrate", str(cal_dir / "recording.kcap"), "-o", str(calib)],
            ["run", str(walk_dir / "recording.kcap"), "--calibration", str(calib), "-o", str(angles),
             "--no-zenoh", "--speed", "max"],
            ["evaluate", str(angles), str(walk_dir / "truth.csv")],
        ]
        for argv in steps:
            typer.secho("$ kinestream " + shlex.join(argv), fg=typer.colors.CYAN, err=True)
            t0 = time.monotonic()
            app(argv, standalone_mode=False)
            typer.echo(f"  ({time.monotonic() - t0:.1f} s)", err=True)
