"""``python -m bench [name ...]``: run the benchmarks (all by default) one after another."""

from __future__ import annotations

import importlib
import pkgutil
import sys
import traceback
from pathlib import Path


def available() -> list[str]:
    here = Path(__file__).resolve().parent
    return sorted(m.name[len("bench_") :] for m in pkgutil.iter_modules([str(here)]) if m.name.startswith("bench_"))


def main(argv: list[str]) -> int:
    names = argv or available()
    failed = []
    for name in names:
        print(f"\n===== bench {name} =====", flush=True)
        try:
            importlib.import_module(f"bench.bench_{name}").main([])
        except Exception:
            traceback.print_exc()
            failed.append(name)
    if failed:
        print(f"\nbenchmarks that failed: {', '.join(failed)}")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
