"""Benchmark driver: collects the sections of ``sim.bench`` and ``companion.ground.bench``.

Each section is a function ``section(quick: bool) -> dict``: it prints its own table on stdout and
returns the numbers that go into the JSON file. Sections are listed in each module's ``SECTIONS``.
"""
from __future__ import annotations

from companion.threads import single_threaded_numerics

single_threaded_numerics()   # before numpy loads (companion/threads.py): a spinning BLAS worker skews CPU times

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

MODULES = ("sim.bench", "companion.ground.bench")


def _sections() -> dict:
    found = {}
    for name in MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        found.update(getattr(mod, "SECTIONS", {}))
    return found


def main(argv: list[str] | None = None) -> int:
    sections = _sections()
    ap = argparse.ArgumentParser(prog="scripts/bench", description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("bench.json"), help="JSON file to write")
    ap.add_argument("--only", nargs="+", choices=sorted(sections), help="run only these sections")
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (for a smoke run)")
    args = ap.parse_args(argv)
    chosen = args.only or list(sections)
    result: dict = {
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "cpu_count": __import__("os").cpu_count()},
        "started_unix_s": time.time(),
        "quick": args.quick,
    }
    for name in chosen:
        print(f"\n== {name} ==", flush=True)
        result.update(sections[name](args.quick))
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2, default=float))  # keep partial results
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
