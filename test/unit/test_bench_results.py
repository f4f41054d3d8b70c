"""The benchmarks' results file (bench/results.py) and its tables (scripts/bench_tables.py).

A figure recorded by two benches survives in one file, recording again replaces only that
figure, the generated Markdown holds every recorded number, and a file that is not a
results file gives one line naming it and is left untouched.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import results  # noqa: E402

TABLES = [sys.executable, str(ROOT / "scripts" / "bench_tables.py")]


def test_record_merges_and_the_tables_hold_every_figure(tmp_path):
    p = tmp_path / "results.json"
    results.record("bench_a", "cost per sample", 0.0594, "ms", baseline=1.27,
                   baseline_label="dense path", target="< 0.5 ms", passed=True,
                   load=(1.25, 1.5), conditions="12^5, 720 samples", path=p)
    results.record("bench_b", "throughput", 168000.0, "samples/s", path=p)
    results.record("bench_a", "speed-up", 99.0, "x", target=">= 50x", passed=True, path=p)
    results.record("bench_a", "speed-up", 144.0, "x", target=">= 50x", passed=True, path=p)
    data = results.read(p)
    assert sorted(data["benches"]) == ["bench_a", "bench_b"]
    assert sorted(data["benches"]["bench_a"]) == ["cost per sample", "speed-up"]
    a = data["benches"]["bench_a"]["cost per sample"]
    assert (a["value"], a["unit"], a["baseline"], a["baseline_label"]) == \
        (0.0594, "ms", 1.27, "dense path")
    assert a["load"] == [1.25, 1.5] and a["passed"] is True
    assert data["benches"]["bench_a"]["speed-up"]["value"] == 144.0     # replaced
    m = a["machine"]
    assert m["cores"] >= 1 and m["cpu"] and "OPENBLAS_NUM_THREADS" in m["blas_threads"]
    assert len(data["benches"]["bench_b"]["throughput"]["load"]) == 1   # now, if not given

    out = tmp_path / "results.md"
    r = subprocess.run(TABLES + ["--results", str(p), "-o", str(out)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    md = out.read_text()
    assert md.count("\n## ") == 2 and "## bench_a" in md and "## bench_b" in md
    row = next(line for line in md.splitlines() if line.startswith("| cost per sample"))
    for s in ("0.0594 ms", "1.27 ms (dense path)", "< 0.5 ms PASS", "12^5, 720 samples",
              "1.25 -> 1.50"):
        assert s in row, (s, row)
    assert "| speed-up | 144 x |" in md and "| speed-up | 99 x |" not in md     # replaced
    assert "168,000 samples/s" in md
    assert f"{m['cores']} cores" in md


@pytest.mark.parametrize("text, says", [
    ("{\"format\": 1, \"benches\": {", "invalid JSON at line 1"),
    ("[1, 2]", "expected an object with \"format\": 1"),
    ("{\"format\": 1, \"benches\": {\"b\": {\"f\": {\"value\": \"fast\", \"unit\": \"ms\"}}}}",
     "must be a finite number"),
    ("{\"format\": 1, \"benches\": {\"b\": {\"f\": {\"unit\": \"ms\"}}}}",
     "with \"value\" and \"unit\""),
])
def test_a_malformed_results_file_gives_one_line_and_is_kept(tmp_path, text, says):
    p = tmp_path / "results.json"
    p.write_text(text)
    with pytest.raises(results.ResultsError, match="results") as e:
        results.read(p)
    assert str(p) in str(e.value) and says in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(results.ResultsError):
        results.record("b", "g", 1.0, "ms", path=p)
    assert p.read_text() == text                       # nothing recorded over it
    out = tmp_path / "results.md"
    r = subprocess.run(TABLES + ["--results", str(p), "-o", str(out)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and not out.exists()
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("bench_tables: ") and says in lines[0]


def test_a_missing_results_file_and_bad_figures_are_refused(tmp_path):
    r = subprocess.run(TABLES + ["--results", str(tmp_path / "none.json")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no results file" in r.stderr
    p = tmp_path / "r.json"
    for kw in ({"value": float("nan")}, {"value": True}, {"value": "1"},
               {"value": 1.0, "baseline": float("inf")}, {"value": 1.0, "load": (1, 2, 3)}):
        with pytest.raises(results.ResultsError):
            results.record("b", "g", kw.pop("value"), "ms", path=p, **kw)
    with pytest.raises(results.ResultsError):
        results.record("", "g", 1.0, "ms", path=p)
    assert not p.exists()


def test_cpu_model_from_cpuinfo(tmp_path):
    f = tmp_path / "cpuinfo"
    f.write_text("processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Test CPU @ 2GHz\n")
    assert results.cpu_model(f) == "Test CPU @ 2GHz"
    assert results.cpu_model(tmp_path / "missing") == "unknown"
    assert json.loads(json.dumps(results.machine()))["cores"] >= 1


def test_the_committed_tables_are_generated_from_the_committed_results():
    """docs/bench/results.md is scripts/bench_tables.py's rendering of results.json (after a
    bench run by hand: `python scripts/bench_tables.py`)."""
    data = results.read(results.DEFAULT_PATH)
    md = results.DEFAULT_PATH.with_suffix(".md")
    assert md.read_text(encoding="utf-8") == results.render(data), \
        f"{md} is not generated from {results.DEFAULT_PATH}: run python scripts/bench_tables.py"
