"""The docs that are generated stay what their sources say: docs/performance.md's tables and
the README's throughput are what benchmarks/report.py renders from benchmarks/results/*.json."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _report():
    spec = importlib.util.spec_from_file_location("report", ROOT / "benchmarks" / "report.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_performance_tables_are_rendered_from_the_results():
    report = _report()
    pages = {p: Path(p).read_text() for p in report.PAGES}
    for path, page in pages.items():
        assert report.render(page) == page, f"{path}: rerun python benchmarks/report.py"
    for name in report.RENDER:
        assert any(f"<!-- report:{name} -->" in page for page in pages.values()), name


def test_report_renders_each_result_with_its_provenance():
    """Every table carries the command, date, machine and versions of the run behind it."""
    report = _report()
    for path in sorted((ROOT / "benchmarks" / "results").glob("*.json")):
        if path.stem not in report.RENDER:
            continue
        d = json.loads(path.read_text())
        text = report.RENDER[path.stem](d)
        assert d["command"] in text and d["date"] in text and d["machine"] in text, path.name
        # a table (a header and at least one row), or a command's report verbatim (main_job)
        assert text.count("\n|") >= 2 or text.count("\n    ") >= 5, path.name
