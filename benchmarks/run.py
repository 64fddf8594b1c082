"""The benchmark suite's entry point: lists what it can run, and runs one.

    python benchmarks/run.py                 # every benchmark, with what it measures
    python benchmarks/run.py NAME [ARGS...]  # run benchmarks/NAME.py or NAME.sh with ARGS

Benchmarks train, time and measure; they are not tests (the suite stays small), and every figure in docs/ names the
one that gives it. Each benchmark's own docstring (or header comment) says how to call it.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def summary(path: Path) -> str:
    """The first line of a script's docstring, or of a shell script's header comment."""
    if path.suffix == ".py":
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        return doc.strip().splitlines()[0] if doc.strip() else ""
    comments = [line[1:].strip() for line in path.read_text().splitlines()[1:] if line.startswith("#")]
    return comments[0] if comments else ""


def benchmarks() -> dict[str, Path]:
    return {p.stem: p for p in sorted(HERE.glob("*.py")) + sorted(HERE.glob("*.sh")) if p.name != Path(__file__).name}


def main(argv: list[str]) -> int:
    found = benchmarks()
    if not argv or argv[0] in ("-h", "--help"):
        width = max(map(len, found))
        print(__doc__.strip().splitlines()[0] + "\n")
        for name, path in found.items():
            print(f"  {name:{width}s}  {summary(path)}")
        return 0
    name, args = argv[0], argv[1:]
    if name not in found:
        print(f"run.py: no benchmark {name!r}; the benchmarks are {', '.join(found)}", file=sys.stderr)
        return 2
    path = found[name]
    command = [sys.executable, str(path), *args] if path.suffix == ".py" else ["bash", str(path), *args]
    return subprocess.call(command)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
