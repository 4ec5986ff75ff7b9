"""``kinestream calibrate`` and ``kinestream solve``: the offline body-model solves."""

from __future__ import annotations

import logging
from pathlib import Path

import typer

from kinestream.errors import CalibrationError, RecordingError

log = logging.getLogger(__name__)


def _load(path: Path):
    from kinestream.estimator.solve import common_grid
    from kinestream.sources import load_recording

    if not path.exists():
        raise RecordingError(f"recording {path} does not exist; pass a .kcap capture or an imported "
                             f"recording")
    try:
        rec = load_recording(path)
    except RecordingError:
        raise
    except (OSError, ValueError) as exc:
        raise RecordingError(f"cannot read recording {path}: {exc}") from None
    t, acc, gyr = common_grid(rec)
    if len(t) < 400:
        raise RecordingError(f"recording {path} holds only {len(t)} pelvis samples; the body model needs "
                             f"at least a few seconds of all seven IMUs")
    return t, acc, gyr


def register(app: typer.Typer) -> None:
    @app.command()
    def calibrate(
        recording: Path = typer.Argument(..., help="Calibration task recording (.kcap): hip/knee/ankle "
                                                   "motions in several DOFs."),
        output: Path = typer.Option(..., "-o", "--output", help="Calibration file to write (JSON)."),
        keyframe_samples: int = typer.Option(40, help="IMU samples preintegrated per keyframe."),
    ) -> None:
        """Self-calibrate the body model on a calibration task and write the calibration file.

        Exits non-zero when LM did not converge or the hips were not excited in several DOFs (the
        file is still written, marked so, for inspection).

        Example: kinestream calibrate s01-calibration/recording.kcap -o calib.json
        """
        from kinestream.estimator.bodymodel import ModelOptions
        from kinestream.estimator.calibration import calibrate_arrays, save_calibration
        from kinestream.estimator.solve import SolveOptions

        t, acc, gyr = _load(recording)
        opts = SolveOptions(model=ModelOptions(samples_per_keyframe=keyframe_samples))
        typer.echo(f"calibrating on {t[-1] - t[0]:.0f} s of {recording} ...", err=True)
        cal = calibrate_arrays(t, acc, gyr, opts, source=str(recording))
        save_calibration(output, cal)
        fit = cal.fit
        typer.echo(f"wrote {output}: error {fit['error_initial']:.1f} -> {fit['error_final']:.1f} in "
                   f"{fit['iterations']} iterations, {fit['runtime_s']:.1f} s")
        for j, ex in cal.excitation.items():
            if j.startswith("hip"):
                state = "well excited" if ex["well_excited"] else "NOT excited in several DOFs"
            else:
                state = "moved" if ex["moved"] else "did NOT move"
            typer.echo(f"  {j:8s} multi-DOF ratio {ex['ratio']:.2f}  {state}")
        if not fit["converged"]:
            raise CalibrationError(f"calibration of {recording} did not converge (error "
                                   f"{fit['error_final']:.1f}); record the calibration task again")
        if not cal.hips_excited:
            raise CalibrationError(f"calibration of {recording} did not excite both hips in several DOFs; "
                                   f"add hip abduction, rotation and circles to the task and record again")

    @app.command()
    def solve(
        recording: Path = typer.Argument(..., help="Recording to solve (.kcap)."),
        output: Path = typer.Option(..., "-o", "--output", help="Angle CSV to write."),
        calibration: Path = typer.Option(None, "--calibration", "-c",
                                         help="Calibration file from `kinestream calibrate`."),
        window: float = typer.Option(30.0, help="Window length, s (the paper's 30 s; 60 s holds hip "
                                     "rotation better, see docs/accuracy.md)."),
        keyframe_samples: int = typer.Option(40, help="IMU samples preintegrated per keyframe."),
    ) -> None:
        """The paper's offline method: windowed LM with calibration priors and the hip I/E drift
        heuristic. Without --calibration the model self-calibrates from the recording (warned):
        from its first window, then from the median statics of up to 15 windows spread over it.

        Example: kinestream solve s01-treadmill/recording.kcap -c calib.json -o angles.csv
        """
        from rich.progress import Progress

        from kinestream.angles_file import write_angle_csv
        from kinestream.estimator.bodymodel import ModelOptions
        from kinestream.estimator.calibration import load_calibration
        from kinestream.estimator.solve import SolveOptions, solve_recording_arrays

        cal = load_calibration(calibration) if calibration is not None else None
        if cal is None:
            typer.echo("warning: no --calibration given: self-calibrating from the recording itself; hip "
                       "centres and hip rotation are less reliable during straight walking", err=True)
        t, acc, gyr = _load(recording)
        opts = SolveOptions(window_s=window, model=ModelOptions(samples_per_keyframe=keyframe_samples))
        with Progress(transient=True) as bar:
            task = bar.add_task("solving windows", total=None)

            def progress(done: int, total: int) -> None:
                bar.update(task, completed=done, total=total)

            res = solve_recording_arrays(t, acc, gyr, cal, opts, progress)
        path = write_angle_csv(output, res.t_s, res.angles_deg)
        rt = [w.runtime_s for w in res.windows]
        typer.echo(f"wrote {path}: {len(res.windows)} windows, {sum(rt):.1f} s solve time "
                   f"({max(rt):.1f} s max per window), {sum(w.restarts for w in res.windows)} drift restarts")
