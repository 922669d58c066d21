"""``mrhil bench [NAME...]``: run the checkout's benchmark scripts (``benchmarks/*.py``).

With no NAME it lists the benchmarks. Each named one runs as ``python benchmarks/NAME.py`` in
the checkout root, one after the other; the exit status is 0 only if all of them succeeded.
Benchmarks live in the source checkout, not in the installed package: outside a checkout this
says so and exits 1.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from bridge.cli import CommandError, HelpFormatter, UsageError

BENCH_DIR = "benchmarks"


def add_subparser(subparsers: Any) -> None:
    """Register ``mrhil bench``."""
    parser = subparsers.add_parser(
        "bench",
        help="run benchmark scripts from the checkout's benchmarks/ folder (list them if none named)",
        description="Run benchmark scripts from the checkout's benchmarks/ folder; with no NAME, list them.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("names", nargs="*", metavar="NAME",
                        help="benchmark name (file stem), e.g. vcan_pingpong")
    parser.add_argument("--root", type=Path, default=None,
                        help="the checkout root (default: found upwards from the current directory)")
    parser.set_defaults(func=run)


def find_root(start: Path | None = None) -> Path:
    """Return the checkout root: the nearest directory upwards holding pyproject.toml and benchmarks/.

    Falls back to the directory above the installed ``bridge`` package (an editable install).

    Raises:
        CommandError: no checkout found.
    """
    start = (start or Path.cwd()).resolve()
    for cand in (start, *start.parents):
        if (cand / "pyproject.toml").is_file() and (cand / BENCH_DIR).is_dir():
            return cand
    import bridge

    pkg_parent = Path(bridge.__file__).resolve().parent.parent
    if (pkg_parent / "pyproject.toml").is_file() and (pkg_parent / BENCH_DIR).is_dir():
        return pkg_parent
    raise CommandError(
        f"no {BENCH_DIR}/ folder found above {start} (benchmarks ship with the source checkout, "
        "not the installed package): run `mrhil bench` inside a mrhil checkout or pass --root"
    )


def list_benchmarks(root: Path) -> dict[str, Path]:
    """Map benchmark name (file stem) to script, for ``root/benchmarks/*.py`` not starting with ``_``."""
    return {p.stem: p for p in sorted((root / BENCH_DIR).glob("*.py")) if not p.name.startswith("_")}


def _first_doc_line(path: Path) -> str:
    import ast

    try:
        doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8")))
    except (OSError, SyntaxError, ValueError):
        return ""
    return doc.strip().splitlines()[0] if doc else ""


def run(args: argparse.Namespace) -> int:
    """List benchmarks, or run the named ones; returns 1 if any failed."""
    if args.root is not None:
        root = args.root.resolve()
        if not (root / BENCH_DIR).is_dir():
            raise UsageError(f"--root {args.root}: no {BENCH_DIR}/ folder there")
    else:
        root = find_root()
    available = list_benchmarks(root)
    if not args.names:
        if not available:
            print(f"no benchmarks in {root / BENCH_DIR}")
            return 0
        width = max(len(name) for name in available)
        for name, path in available.items():
            print(f"{name:<{width}}  {_first_doc_line(path)}")
        return 0
    unknown = [name for name in args.names if name.removesuffix(".py") not in available]
    if unknown:
        raise UsageError(
            f"unknown benchmark {', '.join(map(repr, unknown))}; available: {', '.join(available) or 'none'}"
        )
    failed: list[str] = []
    for name in (n.removesuffix(".py") for n in args.names):
        print(f"== mrhil bench {name}", flush=True)
        t0 = time.monotonic()
        proc = subprocess.run([sys.executable, str(available[name])], cwd=root, check=False)
        took = time.monotonic() - t0
        print(f"== {name}: exit {proc.returncode} after {took:.1f} s", flush=True)
        if proc.returncode != 0:
            failed.append(name)
    if failed:
        print(f"mrhil bench: failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0
