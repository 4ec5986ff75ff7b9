"""``kinestream evaluate``: compare an angle file with a reference."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from kinestream.angles_file import AngleFileError, read_angle_csv
from kinestream.errors import RecordingError
from kinestream.evaluate import angle_errors, errors_as_json, format_table


def register(app: typer.Typer) -> None:
    @app.command()
    def evaluate(
        angles: Path = typer.Argument(..., help="Estimated angles CSV (time_s + 18 angles, deg)."),
        truth: Path = typer.Argument(..., help="Reference angles CSV, e.g. a recording's truth.csv."),
        as_json: bool = typer.Option(False, "--json", help="Print machine-readable JSON."),
        start: float = typer.Option(None, help="Ignore reference samples before this time (s)."),
        end: float = typer.Option(None, help="Ignore reference samples after this time (s)."),
    ) -> None:
        """Absolute RMSE, relative RMSE and peak error per joint, DOF and side.

        Example: kinestream evaluate angles.csv ../shared/recordings/s01-treadmill/truth.csv
        """
        try:
            t_est, est = read_angle_csv(angles)
            t_ref, ref = read_angle_csv(truth)
        except AngleFileError as exc:
            raise RecordingError(str(exc)) from None
        inf = float("inf")
        t_range = (-inf if start is None else start, inf if end is None else end)
        errs = angle_errors(t_est, est, t_ref, ref, t_range)
        if not any(e.n for e in errs):
            raise RecordingError(
                f"{angles} ({len(t_est)} rows) and {truth} ({len(t_ref)} rows) have no time in common with "
                f"finite angles: nothing to compare (a run that ended before its live stream started "
                f"writes a live file with no rows; check the files' time_s columns and --start/--end)")
        if as_json:
            typer.echo(json.dumps(errors_as_json(errs), indent=1))
        else:
            typer.echo(format_table(errs))
