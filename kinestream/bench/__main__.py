"""``python -m kinestream.bench NAME [ARGS]``: run the benchmark module ``kinestream.bench.NAME``."""

import importlib
import pkgutil
import sys

import kinestream.bench as _pkg


def _available() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(_pkg.__path__) if not m.name.startswith("_"))


def main(argv: list[str]) -> int:
    names = _available()
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: python -m kinestream.bench NAME [ARGS]\nbenchmarks: " + ", ".join(names))
        return 0 if argv else 2
    if argv[0] not in names:
        print(f"unknown benchmark {argv[0]!r}; choose one of: {', '.join(names)}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"kinestream.bench.{argv[0]}")
    return int(module.main(argv[1:]) or 0)


sys.exit(main(sys.argv[1:]))
