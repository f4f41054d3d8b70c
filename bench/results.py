"""The benchmarks' results file: every bench script records its headline figures here.

    from results import record
    record("bench_dl", "estimator mean per sample, 12^5", 0.059, "ms",
           baseline=1.27, baseline_label="dense, same run", target="< 0.5 ms", passed=True,
           conditions="bags/healthy_train, 720 samples")

One JSON file (``docs/bench/results.json``, or ``$STR_BENCH_RESULTS``) keyed by bench and
figure; recording a figure again replaces it, the others stay. Each figure carries the
machine it was measured on (CPU model from /proc/cpuinfo, cores), the BLAS thread settings
and the load average, because on a shared machine a figure means little without them and
only a baseline from the same run compares. ``scripts/bench_tables.py`` renders the file as
``docs/bench/results.md``; ``make bench`` runs every bench and then that generator.

A file that is not a results file is refused with one line naming it (never overwritten:
the figures in it would be lost).
"""

from __future__ import annotations

import fcntl
import json
import math
import numbers
import os
import pathlib
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]
DEFAULT_PATH = ROOT / "docs" / "bench" / "results.json"
FORMAT = 1
BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


class ResultsError(ValueError):
    """A results file that cannot be read or a figure that cannot be recorded."""


def results_path(path=None) -> pathlib.Path:
    if path is not None:
        return pathlib.Path(path)
    env = os.environ.get("STR_BENCH_RESULTS")
    return pathlib.Path(env) if env else DEFAULT_PATH


def cpu_model(cpuinfo="/proc/cpuinfo") -> str:
    """The CPU's model name as the kernel reports it ('unknown' where there is none)."""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, val = line.partition(":")
                if key.strip() in ("model name", "Model", "cpu model") and val.strip():
                    return val.strip()
    except OSError:
        pass
    return "unknown"


def machine() -> dict:
    return {"cpu": cpu_model(), "cores": os.cpu_count() or 1,
            "blas_threads": {v: os.environ.get(v, "unset") for v in BLAS_VARS}}


def _number(name, v):
    """A finite int or float (numpy scalars included) as a plain Python number."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
        raise ResultsError(f"{name} must be a finite number, got {v!r}")
    return int(v) if isinstance(v, numbers.Integral) else float(v)


def _load_value(load):
    """Load average as recorded: one number, or [before, after] of the run."""
    if load is None:
        return [round(os.getloadavg()[0], 2)]
    vals = list(load) if isinstance(load, (list, tuple)) else [load]
    if not 1 <= len(vals) <= 2:
        raise ResultsError(f"load must be a number or (before, after), got {load!r}")
    return [round(float(_number("load", v)), 2) for v in vals]


def read(path=None) -> dict:
    """The results file as {"format": 1, "benches": {bench: {figure: record}}}; an empty
    one if the file does not exist. Anything else raises ResultsError (one line)."""
    p = results_path(path)
    if not p.exists():
        return {"format": FORMAT, "benches": {}}
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ResultsError(f"{p}: cannot read the results file: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ResultsError(f"{p}: not a results file: invalid JSON at line {exc.lineno} "
                           f"column {exc.colno}: {exc.msg}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT \
            or not isinstance(data.get("benches"), dict):
        raise ResultsError(f"{p}: not a results file: expected an object with "
                           f"\"format\": {FORMAT} and \"benches\": {{...}}")
    for bench, figs in data["benches"].items():
        if not isinstance(figs, dict):
            raise ResultsError(f"{p}: bench {bench!r}: expected an object of figures")
        for fig, rec in figs.items():
            if not isinstance(rec, dict) or "value" not in rec or "unit" not in rec:
                raise ResultsError(f"{p}: bench {bench!r}, figure {fig!r}: expected an "
                                   f"object with \"value\" and \"unit\"")
            try:
                _number("value", rec["value"])
            except ResultsError as exc:
                raise ResultsError(f"{p}: bench {bench!r}, figure {fig!r}: {exc}") from None
    return data


def record(bench: str, figure: str, value, unit: str, *, baseline=None,
           baseline_label: str | None = None, target: str | None = None,
           passed: bool | None = None, load=None, conditions: str | None = None,
           path=None) -> dict:
    """Merge one figure into the results file and return its record.

    value, baseline: finite numbers in `unit`; baseline_label says what the baseline is
    (measured in the same run); target and passed: the bench's own target and verdict;
    load: the load average (one number or (before, after); now if omitted); conditions:
    what the figure was measured on (data, sizes, other processes)."""
    if not isinstance(bench, str) or not bench or not isinstance(figure, str) or not figure:
        raise ResultsError(f"bench and figure must be non-empty strings, got {bench!r}, "
                           f"{figure!r}")
    if not isinstance(unit, str):
        raise ResultsError(f"{bench}: {figure}: unit must be a string, got {unit!r}")
    rec = {"value": _number(f"{bench}: {figure}: value", value), "unit": unit}
    if baseline is not None:
        rec["baseline"] = _number(f"{bench}: {figure}: baseline", baseline)
        rec["baseline_label"] = baseline_label or "baseline, same run"
    if target is not None:
        rec["target"] = str(target)
    if passed is not None:
        rec["passed"] = bool(passed)
    rec["load"] = _load_value(load)
    if conditions:
        rec["conditions"] = str(conditions)
    rec["machine"] = machine()
    p = results_path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    lock = os.open(p.parent, os.O_RDONLY)          # the folder's lock: no stray lock file
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)           # two benches recording at once both land
        data = read(p)
        data["benches"].setdefault(bench, {})[figure] = rec
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=p.name, suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=1, sort_keys=True)
            f.write("\n")
        os.replace(tmp, p)                         # a reader never sees half a file
    finally:
        os.close(lock)
    return rec


def _fmt(v) -> str:
    if isinstance(v, int):
        return f"{v:,}"
    a = abs(v)
    if a == 0 or 0.01 <= a < 1e6:
        return f"{v:,.4g}" if a < 1000 else f"{v:,.0f}"
    return f"{v:.3g}"


def _cell(s) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def render(data: dict) -> str:
    """The results as Markdown: one table per bench (figure, value, baseline, target,
    conditions), the machine, BLAS threads and load under it."""
    out = ["# Benchmark results", "",
           "Generated by `scripts/bench_tables.py` from [`results.json`](results.json), which",
           "the bench scripts write (`make bench` runs them all, then the generator): do not",
           "edit by hand. A baseline was measured in the same run as its figure; load is the",
           "machine's load average during the run (before -> after). What each benchmark",
           "measures: [benchmarks.md](../benchmarks.md).", ""]
    benches = data.get("benches", {})
    if not benches:
        out += ["No figures recorded yet: run `make bench`.", ""]
    for bench in sorted(benches):
        figs = benches[bench]
        out += [f"## {bench}", "",
                "| figure | value | baseline (same run) | target | conditions | load |",
                "|---|---|---|---|---|---|"]
        machines = []
        for fig in sorted(figs):
            r = figs[fig]
            unit = f" {r['unit']}" if r.get("unit") else ""
            base = ""
            if "baseline" in r:
                base = f"{_fmt(r['baseline'])}{unit} ({r.get('baseline_label', '')})"
            tgt = r.get("target", "")
            if "passed" in r:
                tgt = f"{tgt} {'PASS' if r['passed'] else 'FAIL'}".strip()
            ld = " -> ".join(f"{v:.2f}" for v in r.get("load", []))
            out.append(f"| {_cell(fig)} | {_fmt(r['value'])}{unit} | {_cell(base)} | "
                       f"{_cell(tgt)} | {_cell(r.get('conditions', ''))} | {ld} |")
            m = r.get("machine")
            if m and m not in machines:
                machines.append(m)
        out.append("")
        for m in machines:
            blas = ", ".join(f"{k}={v}" for k, v in sorted(m.get("blas_threads", {}).items()))
            out.append(f"Machine: {m.get('cpu', 'unknown')}, {m.get('cores', '?')} cores; "
                       f"BLAS threads {blas}.")
        out.append("")
    return "\n".join(out).rstrip() + "\n"
