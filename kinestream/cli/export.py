"""``kinestream export``: angle CSV -> OpenSim .mot."""

from __future__ import annotations

from pathlib import Path

import typer

from kinestream.angles_file import AngleFileError, read_angle_csv
from kinestream.errors import RecordingError
from kinestream.mot_file import write_mot


def register(app: typer.Typer) -> None:
    @app.command()
    def export(
        angles: Path = typer.Argument(..., help="Angle CSV (time_s + 18 angles, deg)."),
        output: Path = typer.Option(..., "--output", "-o", help="OpenSim .mot file to write."),
    ) -> None:
        """Export an angle CSV as an OpenSim .mot (gait2392 coordinate names and signs).

        Example: kinestream export angles.csv -o angles.mot
        """
        if output.suffix != ".mot":
            raise RecordingError(f"{output}: the output must end in .mot")
        try:
            t, a = read_angle_csv(angles)
        except AngleFileError as exc:
            raise RecordingError(str(exc)) from None
        path = write_mot(output, t, a, name=angles.stem)
        typer.echo(f"wrote {len(t)} rows to {path}")
