"""Write docs/bench/results.md from the benchmarks' results file (bench/results.py).

    python scripts/bench_tables.py [--results docs/bench/results.json] [-o docs/bench/results.md]

`make bench` runs it after every bench/bench_*.py. A missing or malformed results file is
refused with one line on stderr (exit 2) and the Markdown is left as it was.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import results  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default=None,
                    help="results file (default: $STR_BENCH_RESULTS or docs/bench/results.json)")
    ap.add_argument("-o", "--output", default=None,
                    help="Markdown to write (default: results.md beside the results file)")
    a = ap.parse_args(argv)
    src = results.results_path(a.results)
    if not src.exists():
        print(f"bench_tables: {src}: no results file (run `make bench` first)", file=sys.stderr)
        return 2
    try:
        data = results.read(src)
    except results.ResultsError as exc:
        print(f"bench_tables: {exc}", file=sys.stderr)
        return 2
    out = pathlib.Path(a.output) if a.output else src.with_suffix(".md")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(results.render(data), encoding="utf-8")
    n = sum(len(f) for f in data["benches"].values())
    print(f"bench_tables: {n} figures of {len(data['benches'])} benches -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
