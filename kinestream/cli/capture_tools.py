"""``kinestream inspect``: what a recording holds, per segment, and how healthy the link was."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer

from kinestream.errors import ConfigError
from kinestream.sources import inspect_recording

_COLUMNS = (
    ("segment", "{}", 8),
    ("samples", "{:d}", 8),
    ("rate_hz", "{:.3f}", 9),
    ("duration_s", "{:.2f}", 10),
    ("first_s", "{:.4f}", 9),
    ("last_s", "{:.4f}", 10),
    ("dropped_bytes", "{:d}", 7),
    ("bad_checksums", "{:d}", 6),
    ("counter_gaps", "{:d}", 6),
    ("duplicates", "{:d}", 6),
    ("drift_ppm", "{:+.1f}", 9),
    ("offset_s", "{:+.5f}", 10),
)
_HEADERS = {"dropped_bytes": "dropped", "bad_checksums": "badchk", "counter_gaps": "gaps",
            "duplicates": "dups"}


def _cell(fmt: str, value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return fmt.format(value)


def format_inspect(summary: dict) -> str:
    """Human-readable table of :func:`kinestream.sources.inspect_recording` output."""
    lines = [f"{summary['path']}  ({summary.get('format') or summary['type']})"]
    if summary.get("truncated_bytes"):
        lines.append(f"partial last record: {summary['truncated_bytes']} bytes ignored")
    lines.append("  ".join(_HEADERS.get(k, k).rjust(w) if k != "segment" else k.ljust(w)
                           for k, _, w in _COLUMNS))
    for seg, d in summary["segments"].items():
        cells = []
        for key, fmt, width in _COLUMNS:
            if key == "segment":
                cells.append(seg.ljust(width))
            else:
                cells.append(_cell(fmt, d.get(key)).rjust(width))
        lines.append("  ".join(cells))
    lines.append("times in s on the pelvis clock; drift/offset: device clock vs the pelvis clock")
    return "\n".join(lines)


def _json_safe(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    return obj


def _parse_map(items: list[str]) -> dict[str, str] | None:
    out = {}
    for item in items:
        key, sep, seg = item.partition("=")
        if not sep or not key.strip() or not seg.strip():
            raise ConfigError(f"--map {item!r}: expected KEY=SEGMENT, e.g. --map 00B421AF=shank_r")
        out[key.strip()] = seg.strip()
    return out or None


def register(app: typer.Typer) -> None:
    @app.command()
    def inspect(
        path: Path = typer.Argument(..., help="A .kcap capture, APDM .h5 file or MT Manager export."),
        as_json: bool = typer.Option(False, "--json", help="Print machine-readable JSON."),
        mapping: list[str] = typer.Option(
            None, "--map", help="KEY=SEGMENT: device id, sensor label or file stem -> segment (repeatable)."
        ),
    ) -> None:
        """Per segment: samples, rate, duration, first/last time, link errors, clock drift and offset.

        Example: kinestream inspect ../shared/recordings/s01-home/recording.kcap --json
        """
        summary = inspect_recording(path, segment_map=_parse_map(mapping or []))
        if as_json:
            typer.echo(json.dumps(_json_safe(summary), indent=1))
        else:
            typer.echo(format_inspect(summary))
