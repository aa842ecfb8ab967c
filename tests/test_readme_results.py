"""Every number the README's results tables quote is read from a committed file.

* The "Measured" table: each row names ``benchmarks/results/<name>.json``; every number of its *result*
  column must be one of that file's measured numbers, rounded as printed (a number printed with % may be a
  fraction in the file, one printed with k thousands), and every number of its *setting* column must occur in
  the file (a value, a number inside one of its strings or keys, or the length of one of its lists). The
  *target* column states goals, which no result file holds, and is not checked.
* The results tables (every table of the "Results against the paper" section, and any README table with an
  "ours" column) must each name their source in the prose above them, within their section:

  - ``results/<dataset>/<mode>/<stop rule>/summary.json`` (``eval.results_summary``; in backticks or as a
    link): the file must exist and pass the schema check, every row's first cell must name one of its methods
    (the method's ``label`` or its id), and every number of the row outside the first column and the
    "paper" columns must be one of that method's numbers in the file, rounded as printed;
  - ``results/<dataset>/live/<stop rule>/live_vs_cached.json`` (``eval.mode_agreement``): the same check against
    the method's numbers there (cached and live accuracy, their difference and interval, starts);
  - or, for a table from an evaluation that was never committed, the words ``the evaluation of
    YYYY-MM-DD, whose report was not committed`` (what the README already says of those tables): such a
    table is not checked, but it can no longer pass unmarked.

  A marker covers every table after it in its section, up to the next marker. The phrases "5 cm / 5°" and
  "20 cm / 90°" name a threshold, not a result, and are skipped.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any, Iterator

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"

SUMMARY_MARKER = re.compile(r"results/[\w.-]+/[\w.-]+/[\w.-]+/summary\.json")
AGREEMENT_MARKER = re.compile(r"results/[\w.-]+/live/[\w.-]+/live_vs_cached\.json")
UNCOMMITTED_MARKER = re.compile(r"the\s+evaluation\s+of\s+(\d{4}-\d{2}-\d{2}),\s+whose\s+report\s+was\s+not\s+committed",
                                re.I)  # across line breaks, as Markdown prose wraps
THRESHOLD_PHRASES = re.compile(r"\b(?:5 cm / 5°|20 cm / 90°)")
# A number standing alone: not part of a word or an identifier (test-00, p90, 7-Scenes, 50-frame, 2-spp);
# the signs include the typographic minus; a suffix % (with or without a space), k or x is kept.
NUMBER = re.compile(r"(?<![\w.\-−+])([−+-]?)(\d+(?:\.\d+)?)(?![\w.]*\d)(?!-\w)(\s?%|k\b|x\b)?")

UNITS = ("ms", "s", "MB", "GB", "dB", "cm", "m", "deg", "points", "x", "%", "°", "k")
COUNTED = re.compile(r"\s+(?!(?:" + "|".join(map(re.escape, UNITS)) + r")(?![\w]))[A-Za-z]")

# ----------------------------------------------------------------------------------------- Markdown


def sections(text: str) -> dict[str, list[str]]:
    """``## `` heading -> its lines."""
    out: dict[str, list[str]] = {}
    current = ""
    for line in text.splitlines():
        if line.startswith("## "):
            current = line[3:].strip()
            out[current] = []
        else:
            out.setdefault(current, []).append(line)
    return out


def cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def tables(lines: list[str]) -> Iterator[tuple[int, list[str], list[list[str]]]]:
    """(index of the header line, header cells, body rows) of each Markdown table in ``lines``."""
    i = 0
    while i < len(lines):
        if lines[i].startswith("|") and i + 1 < len(lines) and re.match(r"^\|(\s*:?-+:?\s*\|)+\s*$", lines[i + 1]):
            j = i + 2
            rows = []
            while j < len(lines) and lines[j].startswith("|"):
                rows.append(cells(lines[j]))
                j += 1
            yield i, cells(lines[i]), rows
            i = j
        else:
            i += 1


def numbers(text: str, context: bool = False) -> list:
    """(as printed, value, decimals, suffix) of every stand-alone number in ``text`` (thresholds skipped).

    ``context``: pairs (number, kind) instead, kind "interval" inside [...], "count" for a whole number that a
    word other than a unit follows ("2 local workers", "adapt 60 frames"), else "result"."""
    text = THRESHOLD_PHRASES.sub(" ", text.replace("`", " "))
    out = []
    for m in NUMBER.finditer(text):
        sign, digits, suffix = m.group(1), m.group(2), (m.group(3) or "").strip()
        value = float(digits) * (-1 if sign in ("-", "−") else 1)
        decimals = len(digits.split(".")[1]) if "." in digits else 0
        n = (m.group(0).strip(), value, decimals, suffix)
        if not context:
            out.append(n)
            continue
        kind = "result"
        if text[:m.start()].count("[") > text[:m.start()].count("]"):
            kind = "interval"
        elif decimals == 0 and not suffix and COUNTED.match(text, m.end()):
            kind = "count"
        out.append((n, kind))
    return out


def matches(printed: tuple[str, float, int, str], candidates: list[float]) -> bool:
    """Whether a printed number is one of ``candidates`` rounded as printed (% also from a fraction, k from
    thousands)."""
    _, value, decimals, suffix = printed
    scales = [1.0] + ([100.0] if suffix == "%" else []) + ([1e-3] if suffix == "k" else [])
    for c in candidates:
        for s in scales:
            v = c * s
            if math.isfinite(v) and round(v, decimals) == round(value, decimals) and \
                    f"{abs(v):.{decimals}f}" == f"{abs(value):.{decimals}f}":
                return True
    return False


# ----------------------------------------------------------------------------------------- JSON numbers


def leaves(node: Any, skip: tuple[str, ...] = ()) -> Iterator[Any]:
    """Every leaf of a JSON tree (values of keys in ``skip`` left out at the top level)."""
    if isinstance(node, dict):
        for k, v in node.items():
            if k not in skip:
                yield from leaves(v)
    elif isinstance(node, list):
        for v in node:
            yield from leaves(v)
    else:
        yield node


def numeric(values) -> list[float]:
    return [float(v) for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]


def everything(node: Any) -> list[float]:
    """Numbers anywhere in a JSON tree: values, numbers inside strings and keys, lengths of lists."""
    out: list[float] = []

    def walk(n):
        if isinstance(n, dict):
            for k, v in n.items():
                out.extend(float(x) for x in re.findall(r"\d+(?:\.\d+)?", k))
                walk(v)
        elif isinstance(n, list):
            out.append(float(len(n)))
            for v in n:
                walk(v)
        elif isinstance(n, str):
            out.extend(float(x) for x in re.findall(r"\d+(?:\.\d+)?", n))
        elif isinstance(n, (int, float)) and not isinstance(n, bool):
            out.append(float(n))

    walk(node)
    return out


def benchmark_numbers(result: dict[str, Any]) -> tuple[list[float], list[float], list[float]]:
    """(results, measured, counts) of a benchmarks/results file. Results: the metrics' values (a file without a
    ``metrics`` section, an older format: its ``overall`` section, else everything but the settings).
    Measured: every number outside the settings and the machine (an interval in ``comparisons``). Counts: the
    whole numbers in the metrics' names (``pool_2_workers_s``) and in the settings (workers, frames)."""
    metrics = result.get("metrics")
    measured = numeric(leaves(result, skip=("settings", "machine")))
    settings = [v for v in everything(result.get("settings")) if v == int(v)]
    if not isinstance(metrics, dict):
        values = numeric(leaves(result["overall"])) if "overall" in result else measured
        return values, measured, settings
    values = numeric(m.get("value") for m in metrics.values() if isinstance(m, dict))
    names = [float(t) for k in metrics for t in k.split("_") if t.isdigit()]
    return values, values + measured, names + settings


def benchmark_rows(text: str) -> list[dict[str, str]]:
    lines = sections(text)["Measured"]
    found = [(h, rows) for _, h, rows in tables(lines) if h[:4] == ["benchmark", "setting", "result", "target"]]
    assert len(found) == 1, "README: the Measured section needs its one | benchmark | setting | result | target | table"
    return [dict(zip(found[0][0], r)) for r in found[0][1]]


def check_benchmark_row(row: dict[str, str], result: dict[str, Any]) -> list[str]:
    """The problems of one Measured row against its results file ([] when every number agrees)."""
    values, measured, counts = benchmark_numbers(result)
    problems = []
    nums = numbers(row["result"], context=True)
    if not nums:
        problems.append("its result cell holds no number")
    for n, kind in nums:
        pool = {"result": values, "interval": measured, "count": counts + values}[kind]
        if not matches(n, pool):
            where = {"result": "the file's metrics", "interval": "the file", "count": "the file's settings or "
                                                                                      "metric names"}[kind]
            problems.append(f"result {n[0]!r} is not in {where} (rounded as printed)")
    anywhere = everything(result)
    for n in numbers(row["setting"]):
        if not matches(n, anywhere):
            problems.append(f"setting {n[0]!r} is not in the file")
    return problems


# ----------------------------------------------------------------------------------------- results tables


def results_tables(text: str) -> list[dict[str, Any]]:
    """Every results table of the README with its section, header, rows and the marker covering it:
    ``{"source": "summary", "path": ...}``, ``{"source": "uncommitted", "date": ...}`` or None."""
    out = []
    for name, lines in sections(text).items():
        marker = None
        consumed = 0
        for start, header, rows in tables(lines):
            prose = "\n".join(lines[consumed:start])
            found = [(m.start(), {"source": "summary", "path": m.group(0)}) for m in SUMMARY_MARKER.finditer(prose)]
            found += [(m.start(), {"source": "agreement", "path": m.group(0)}) for m in AGREEMENT_MARKER.finditer(prose)]
            found += [(m.start(), {"source": "uncommitted", "date": m.group(1)})
                      for m in UNCOMMITTED_MARKER.finditer(prose)]
            if found:
                marker = max(found, key=lambda f: f[0])[1]
            consumed = start + 2 + len(rows)
            in_scope = name == "Results against the paper" or any(h.lower().startswith("ours") for h in header)
            if in_scope:
                out.append({"section": name, "header": header, "rows": rows, "marker": marker})
    return out


def summary_numbers(summary: dict[str, Any], method: str) -> list[float]:
    """Every number the summary holds for ``method``: its row, its sparse-stream row, its paired differences."""
    row = dict(summary["methods"].get(method) or {})
    row.pop("paper", None)  # the paper's numbers are not ours
    found = numeric(leaves(row))
    found += numeric(leaves((summary.get("sparse") or {}).get(method)))
    found += numeric(leaves({r: d.get(method) for r, d in (summary.get("versus_stop_rules") or {}).items()}))
    lvb = summary.get("learned_vs_best_baseline") or {}
    if method in (lvb.get("learned"), lvb.get("baseline")):
        found += numeric(leaves(lvb))
    return found


def row_methods(summary: dict[str, Any], first_cell: str) -> list[str]:
    """The summary's methods a row names: their label or id occurs in the row's first cell."""
    plain = first_cell.replace("`", "").replace("*", "")
    return [m for m, r in summary["methods"].items() if r["label"] in plain or m in plain]


def check_results_table(table: dict[str, Any], root: Path = REPO) -> list[str]:
    """The problems of one results table ([] when it is marked and, if sourced, every number agrees)."""
    from eval.results_summary import read_summary

    marker = table["marker"]
    where = f"{table['section']}: table | {' | '.join(table['header'])} |"
    if marker is None:
        return [f"{where}: names no source (results/<dataset>/<mode>/<rule>/summary.json, or 'the evaluation of "
                f"YYYY-MM-DD, whose report was not committed')"]
    if marker["source"] == "uncommitted":
        return []
    path = root / marker["path"]
    if not path.is_file():
        return [f"{where}: its source {marker['path']} does not exist"]
    if marker["source"] == "agreement":
        from eval.mode_agreement import read_agreement

        record = read_agreement(path.parent)
        summary = {"methods": {m: {**r, "label": r["label"]} for m, r in record["methods"].items()}}
        numbers_of = lambda m: numeric(leaves({k: v for k, v in summary["methods"][m].items()  # noqa: E731
                                               if k != "scenes"}))
    else:
        summary = read_summary(path)
        numbers_of = lambda m: summary_numbers(summary, m)  # noqa: E731
    problems = []
    checked = [i for i, h in enumerate(table["header"]) if i > 0 and not h.lower().startswith("paper")]
    for row in table["rows"]:
        methods = row_methods(summary, row[0])
        if not methods:
            problems.append(f"{where}: row {row[0]!r} names no method of {marker['path']}")
            continue
        allowed = [v for m in methods for v in numbers_of(m)]
        for i in checked:
            for n in numbers(row[i] if i < len(row) else ""):
                if not matches(n, allowed):
                    problems.append(f"{where}: row {row[0]!r}, {table['header'][i]!r}: {n[0]!r} is not in "
                                    f"{marker['path']}")
    return problems


# ----------------------------------------------------------------------------------------- the tests


def test_the_measured_table_agrees_with_the_benchmark_results():
    rows = benchmark_rows(README.read_text())
    assert len(rows) >= 10
    problems = []
    for row in rows:
        name = row["benchmark"].strip("`")
        path = REPO / "benchmarks" / "results" / f"{name}.json"
        if not path.is_file():
            problems.append(f"{name}: {path.relative_to(REPO)} does not exist")
            continue
        problems += [f"{name}: {p}" for p in check_benchmark_row(row, json.loads(path.read_text()))]
    assert not problems, "\n".join(problems)


def test_every_results_table_names_its_source_and_agrees_with_it():
    found = results_tables(README.read_text())
    assert found, "README: no results table found (the 'Results against the paper' section)"
    problems = [p for t in found for p in check_results_table(t)]
    assert not problems, "\n".join(problems)


def test_committed_summaries_have_the_schema():
    from eval.results_summary import read_summary

    for path in sorted((REPO / "results").glob("**/summary.json")):
        s = read_summary(path)
        assert path.parent.name == s["stop_rule"] and path.parent.parent.name == s["mode"], path


def test_the_checks_catch_unsourced_and_wrong_numbers():
    row = {"benchmark": "`x`", "setting": "16 starts", "result": "2 workers 1.88x faster; 95 % at 5 cm / 5°",
           "target": "≤ 3 s"}
    result = {"metrics": {"speedup_2_workers": {"value": 1.8812}, "agreement": {"value": 0.951}},
              "settings": {"starts": 16}}
    assert check_benchmark_row(row, result) == []
    assert any("'1.89x'" in p for p in check_benchmark_row({**row, "result": "1.89x"}, result))
    assert any("setting '17'" in p for p in check_benchmark_row({**row, "setting": "17 starts"}, result))
    text = ("## Results against the paper\n\nintro\n\n| method | ours | paper |\n|---|---|---|\n| A | 1.0 % | 2 |\n\n"
            "the evaluation of 2026-12-17, whose report was not committed.\n\n| method | ours |\n|---|---|\n| A | 1 |\n")
    first, second = results_tables(text)
    assert check_results_table(first) and "names no source" in check_results_table(first)[0]
    assert second["marker"] == {"source": "uncommitted", "date": "2026-12-17"} and check_results_table(second) == []


@pytest.fixture(scope="module")
def summary_root(tmp_path_factory) -> Path:
    """A repository-like folder with a summary.json made from a fixture evaluation (the oracle scene)."""
    from eval import protocol as P
    from eval.results_summary import export_results
    from policy.fixtures.oracle_scene import build_oracle_dataset

    root = tmp_path_factory.mktemp("readme")
    data = build_oracle_dataset(root / "data", scenes=1, test_starts=3)
    out = root / "out"
    config = P.EvalConfig(workers=1, max_steps=10)
    units = P.plan_units({"dense": P.dataset_scenes(data)}, ["no-movement", "turn-around"], config,
                         out / "results")
    P.run_units(units, config, out / "results", progress=False)
    export_results(out, root / "results" / "oracle")
    return root


def test_a_table_sourced_from_a_summary_is_checked_against_it(summary_root):
    from eval.results_summary import read_summary

    rel = "results/oracle/cached/ambiguity/summary.json"
    s = read_summary(summary_root / rel)
    nm, ta = s["methods"]["no-movement"], s["methods"]["turn-around"]
    good = (f"## Results against the paper\n\nFrom [`{rel}`]({rel}).\n\n| method | ours | paper |\n|---|---|---|\n"
            f"| {nm['label']} | {nm['acc_5cm_5deg']:.1f} % [{nm['ci95'][0]:.1f}, {nm['ci95'][1]:.1f}] | 9.35 % |\n"
            f"| `turn-around` | {ta['acc_5cm_5deg']:.2f} % | 25.00 % |\n")
    (table,) = results_tables(good)
    assert table["marker"] == {"source": "summary", "path": rel}
    assert check_results_table(table, summary_root) == []
    wrong = good.replace(f"| {nm['acc_5cm_5deg']:.1f} %", f"| {nm['acc_5cm_5deg'] + 0.1:.1f} %")
    assert any("is not in results/oracle" in p for p in check_results_table(results_tables(wrong)[0], summary_root))
    unknown = good.replace("| `turn-around` |", "| Scene-descent |")
    assert any("names no method" in p for p in check_results_table(results_tables(unknown)[0], summary_root))
    missing = good.replace(rel, "results/oracle/cached/paper/summary.json")
    assert any("does not exist" in p for p in check_results_table(results_tables(missing)[0], summary_root))


def test_a_table_sourced_from_a_live_against_cached_record_is_checked_against_it(tmp_path):
    from aclkit import fileio
    from eval.mode_agreement import AGREEMENT_FILE, AGREEMENT_FORMAT, AGREEMENT_VERSION

    rel = f"results/x/live/ambiguity/{AGREEMENT_FILE}"
    row = {"label": "Turn-around", "starts": 40, "scenes": ["x-test-00"],
           "fine": {"cached": {"acc": 35.0, "successes": 14, "ci95": [22.1, 50.5]},
                    "live": {"acc": 37.5, "successes": 15, "ci95": [24.2, 52.9]},
                    "difference": 2.5, "ci95": [-5.0, 10.0], "agree": True}}
    fileio.write_json(tmp_path / rel, {"format": AGREEMENT_FORMAT, "version": AGREEMENT_VERSION,
                                       "methods": {"turn-around": row}})
    good = (f"## Results against the paper\n\nFrom `{rel}`.\n\n| method | starts | cached | live | live − cached |\n"
            "|---|---|---|---|---|\n| Turn-around | 40 | 35.0 % | 37.5 % | +2.5 [−5.0, +10.0] |\n")
    (table,) = results_tables(good)
    assert table["marker"] == {"source": "agreement", "path": rel}
    assert check_results_table(table, tmp_path) == []
    assert any("'37.6 %'" in p for p in check_results_table(results_tables(good.replace("37.5 %", "37.6 %"))[0],
                                                          tmp_path))
