"""The ``kinestream`` command line: thin wrappers over the library.

Each command group lives in its own module with a ``register(app)`` function; this module only
assembles them and turns :class:`~kinestream.errors.KinestreamError` into one clear line.
"""

from __future__ import annotations

import logging
import sys

import typer

from kinestream.errors import KinestreamError

app = typer.Typer(
    name="kinestream",
    help="Hip, knee and ankle joint angles from seven body-worn IMUs, live.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages.")) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def _register_all() -> None:
    from kinestream.cli import capture_tools as _capture_tools
    from kinestream.cli import capture_tools_live as _capture_tools_live
    from kinestream.cli import demo as _demo
    from kinestream.cli import estimate as _estimate
    from kinestream.cli import evaluate as _evaluate
    from kinestream.cli import export as _export
    from kinestream.cli import monitor as _monitor
    from kinestream.cli import run as _run
    from kinestream.cli import simulate as _simulate

    for module in (_evaluate, _monitor, _capture_tools_live, _simulate, _capture_tools, _estimate, _run,
                   _export, _demo):
        module.register(app)


_register_all()


def main() -> None:
    """Console entry point."""
    try:
        app()
    except KinestreamError as exc:
        typer.echo(f"kinestream: error: {exc}", err=True)
        raise SystemExit(exc.exit_code) from None
