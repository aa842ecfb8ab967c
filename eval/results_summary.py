"""The committed form of an evaluation: ``summary.json`` per (stop rule, perception mode), and its report's Markdown.

``export_results(out, dest)`` reads an evaluation folder ``out`` (``eval.cli``'s ``--out``: one rule's
``results/``, or one folder per rule) and writes::

    <dest>/<mode>/<stop rule>/summary.json   one per stop rule x perception mode (this schema)
    <dest>/<mode>/<stop rule>/report.md      that rule's report (+ figures/curve*.png)
    <dest>/<mode>/report.md                  the report with every rule side by side, when several ran
    <dest>/live/<stop rule>/live_vs_cached.json   a live run's agreement with the cached one (eval.mode_agreement)

``make eval RESULTS=results/<dataset>`` (``aclkit eval --summary-out``) does this after the report. Only the
accuracy curves travel with the Markdown; the per-scene pictures stay in the full report (their links in the
copy say so).

``summary.json`` (``SUMMARY_FORMAT``, version ``SUMMARY_VERSION``)::

    {"format", "version", "dataset", "split": "test", "stream": "dense", "scenes": [ids],
     "starts_per_scene": n (or {scene: n} when they differ), "stop_rule", "mode", "revisits" (cached
     mode: "frozen" or "live"; null live), "max_steps", "seed",
     "thresholds", "settings_key", "git": {"commit", "dirty"} | null, "date" (UTC),
     "ci95_method": "wilson", "headline_learned": <method id> | null,
     "methods": {<method id>: {"label", "kind", "acts", "headline", "episodes",
                               "acc_5cm_5deg", "ci95", "mean_steps", "successes_5cm_5deg",
                               "acc_20cm_90deg", "ci95_20cm_90deg", "mean_steps_20cm_90deg",
                               "successes_20cm_90deg", "end_reasons", "paper"}},
     "learned_vs_best_baseline": {"learned", "baseline", "difference", "ci95", "starts"} | null,
     "sparse": {<method id>: {"label", "starts", "scenes", "dense", "sparse", "sparse_minus_dense"}},
     "versus_stop_rules": {<other rule>: {<method id>: {"difference", "ci95", "starts"}}}}

Accuracies are percent of the episodes; ``ci95`` is the Wilson score 95 % interval of the accuracy
(``eval.episodes.wilson_interval``); ``mean_steps`` is the mean number of actions of the episodes that
succeed at 5 cm / 5° (the paper's #steps; ``mean_steps_20cm_90deg`` at 20 cm / 90°), null when none does.
Differences are points, paired over the common starts, with paired bootstrap 95 % intervals
(``eval.episodes.paired_difference``); ``versus_stop_rules`` is this rule minus the other. The settings key
hashes the settings keys of every results file it summarises (``eval.protocol.settings_key``).
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from pathlib import Path
from typing import Any

from aclkit import fileio
from aclkit.fileio import FormatError
from aclkit.provenance import git_revision, utc_now
from eval import methods as M
from eval.episodes import Episode, paired_difference, summarise, wilson_interval
from eval.mode_agreement import AGREEMENT_FILE, read_agreement
from eval.report_metrics import dense_vs_sparse, learned_vs_best_baseline
from eval.report_results import Results, headline_learned, is_sampled, label, load_results, method_order, paper_key

SUMMARY_FORMAT = "aclkit-eval-summary"
SUMMARY_VERSION = 1
CI95_METHOD = "wilson"
REQUIRED = ("dataset", "scenes", "starts_per_scene", "stop_rule", "mode", "methods")
METHOD_FIELDS = ("label", "acc_5cm_5deg", "acc_20cm_90deg", "mean_steps", "episodes", "ci95")
COPIED_FIGURES = re.compile(r"curve[\w.-]*")  # the report's pictures that travel with the committed Markdown


def _r(v: float | None, digits: int = 4) -> float | None:
    return None if v is None else round(float(v), digits)


def _interval(ci: list[float] | None) -> list[float] | None:
    return None if ci is None else [_r(ci[0]), _r(ci[1])]


def _difference(d: dict[str, Any] | None) -> dict[str, Any] | None:
    return None if not d else {"difference": _r(d["difference"]), "ci95": _interval(d["ci95"]), "starts": d["starts"]}


def dataset_name(res: Results, run: dict[str, Any] | None) -> str:
    """The dataset's folder name: from the run record's ``data``, else from a results file's scene folder
    (``<dataset>/scenes/<scene id>``)."""
    if run and run.get("data"):
        return Path(str(run["data"])).resolve().name
    for head in res.headers:
        if head.get("scene_dir"):
            return Path(head["scene_dir"]).resolve().parent.parent.name
    return "unknown"


def method_summary(method: str, eps: list[Episode], headline: str | None) -> dict[str, Any]:
    s = summarise(eps)
    fine = sum(e.success for e in eps)
    coarse = sum(e.coarse_success for e in eps)
    key = paper_key(method)
    paper_fine, paper_coarse = M.PAPER_FINE.get(key), M.PAPER_COARSE.get(key)
    paper = None
    if not is_sampled(method) and (paper_fine or paper_coarse):  # the paper's rows act on the most likely action
        paper = {"acc_5cm_5deg": paper_fine[0] if paper_fine else None,
                 "mean_steps": paper_fine[1] if paper_fine else None,
                 "acc_20cm_90deg": paper_coarse[0] if paper_coarse else None,
                 "mean_steps_20cm_90deg": paper_coarse[1] if paper_coarse else None}
    learned = M.is_learned(method)
    return {"label": label(method), "kind": "learned" if learned else "baseline",
            "acts": ("sampled" if is_sampled(method) else "most likely action") if learned else None,
            "headline": method == headline, "episodes": len(eps),
            "acc_5cm_5deg": _r(s["accuracy"]), "ci95": _interval(wilson_interval(fine, len(eps))),
            "mean_steps": _r(s["steps"]), "successes_5cm_5deg": fine,
            "acc_20cm_90deg": _r(s["coarse_accuracy"]), "ci95_20cm_90deg": _interval(wilson_interval(coarse, len(eps))),
            "mean_steps_20cm_90deg": _r(s["coarse_steps"]), "successes_20cm_90deg": coarse,
            "end_reasons": s.get("end_reasons"), "paper": paper}


def evaluation_summary(folder: Path, versus: dict[str, Results] | None = None) -> dict[str, Any]:
    """The ``summary.json`` record of one evaluation folder (one stop rule); ``versus``: other rules' results
    (rule -> Results over the same starts) to record this rule's paired difference from."""
    folder = Path(folder)
    res = load_results(folder / "results")
    if not res.episodes:
        raise FormatError(folder / "results", "no results files: run the evaluation first")
    run = fileio.read_json(folder / "run.json") if (folder / "run.json").is_file() else None
    protocol = res.headers[0].get("protocol", {})
    methods = res.methods("dense")
    headline = headline_learned(methods)
    dense = {m: res.episodes[("dense", m)] for m in methods}
    scenes = sorted({e.scene for eps in dense.values() for e in eps})
    per_scene = {s: len({e.start_index for eps in dense.values() for e in eps if e.scene == s}) for s in scenes}
    counts = set(per_scene.values())
    overall = [{"stream": "dense", "method": m, **summarise(eps)} for m, eps in dense.items()]
    keys = sorted(f"{h.get('stream')}/{h.get('method')}/{h.get('scene')}/{h.get('settings_key')}" for h in res.headers)
    max_steps = max(int(h.get("protocol", {}).get("max_steps", 100)) for h in res.headers)
    out: dict[str, Any] = {
        "format": SUMMARY_FORMAT, "version": SUMMARY_VERSION, "dataset": dataset_name(res, run),
        "split": protocol.get("split", "test"),
        "stream": "dense", "scenes": scenes, "starts_per_scene": counts.pop() if len(counts) == 1 else per_scene,
        "stop_rule": res.stop_rule, "mode": protocol.get("mode"),
        # cached mode's revisits (policy.agent.env.Revisits); runs made before the option existed were frozen
        "revisits": protocol.get("revisits", "frozen") if protocol.get("mode") == "cached" else None,
        "max_steps": protocol.get("max_steps"),
        "seed": protocol.get("seed"), "thresholds": protocol.get("thresholds"),
        "settings_key": hashlib.sha256("\n".join(keys).encode()).hexdigest()[:16],
        "git": git_revision(), "date": utc_now(), "ci95_method": CI95_METHOD, "headline_learned": headline,
        "methods": {m: method_summary(m, eps, headline) for m, eps in sorted(dense.items(), key=lambda kv: method_order(kv[0]))},
        "learned_vs_best_baseline": None, "sparse": {}, "versus_stop_rules": {},
    }
    lvb = learned_vs_best_baseline(res, overall)
    if lvb:
        out["learned_vs_best_baseline"] = {"learned": lvb["learned"], "baseline": lvb["baseline"],
                                           **_difference(lvb)}
    for r in dense_vs_sparse(res, max_steps):
        out["sparse"][r["method"]] = {
            "label": r["label"], "starts": r["starts"], "scenes": r["scenes"],
            **{s: {"acc_5cm_5deg": _r(r[s]["accuracy"]), "mean_steps": _r(r[s]["steps"]),
                   "ci95": _interval(r[s].get("accuracy_ci95"))} for s in ("dense", "sparse")},
            "sparse_minus_dense": _difference(r["sparse_minus_dense"])}
    for rule, other in (versus or {}).items():
        if rule == out["stop_rule"]:
            continue
        out["versus_stop_rules"][rule] = {
            m: _difference(paired_difference(eps, other.episodes[("dense", m)]))
            for m, eps in dense.items() if ("dense", m) in other.episodes}
    return out


def check_summary(record: Any, path: Path | str = "summary.json") -> dict[str, Any]:
    """``record`` if it has the summary schema; FormatError naming ``path`` and the first missing or wrong key."""
    path = Path(path)
    if not isinstance(record, dict) or record.get("format") != SUMMARY_FORMAT:
        raise FormatError(path, f"not an evaluation summary (format {SUMMARY_FORMAT!r})")
    if record.get("version") != SUMMARY_VERSION:
        raise FormatError(path, f"summary version {record.get('version')}, this reader knows {SUMMARY_VERSION}")
    for key in REQUIRED:
        if key not in record:
            raise FormatError(path, f"missing {key!r}")
    if not isinstance(record["methods"], dict) or not record["methods"]:
        raise FormatError(path, "'methods' must be a non-empty mapping of method id to its numbers")
    for method, row in record["methods"].items():
        for key in METHOD_FIELDS:
            if not isinstance(row, dict) or key not in row:
                raise FormatError(path, f"methods[{method!r}]: missing {key!r}")
        ci = row["ci95"]
        if row["acc_5cm_5deg"] is not None and not (isinstance(ci, list) and len(ci) == 2 and
                                                     ci[0] <= row["acc_5cm_5deg"] <= ci[1]):
            raise FormatError(path, f"methods[{method!r}]: ci95 {ci} must be [lo, hi] around the accuracy")
    return record


def read_summary(path: Path | str) -> dict[str, Any]:
    """A committed ``summary.json``, checked (``check_summary``)."""
    path = Path(path)
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise FormatError(path, f"unreadable summary: {e}") from e
    return check_summary(record, path)


def _copy_report(src: Path, dst: Path) -> list[Path]:
    """``src/report.md`` into ``dst`` with the figures it links that match ``COPIED_FIGURES``; the links of the
    others become a line saying where the picture is."""
    if not (src / "report.md").is_file():
        return []
    written = []

    def link(m: re.Match) -> str:
        name = m.group(2)
        if COPIED_FIGURES.fullmatch(name) and (src / "figures" / f"{name}.png").is_file():
            target = dst / "figures" / f"{name}.png"
            with fileio.atomic_path(target) as tmp:
                shutil.copyfile(src / "figures" / f"{name}.png", tmp)
            written.append(target)
            return m.group(0)
        return f"(picture `{name}.png`: in the full report, not committed)"

    text = re.sub(r"!\[([^\]]*)\]\(figures/([^)]+)\.png\)", lambda m: link(m), (src / "report.md").read_text())
    fileio.write_text(dst / "report.md", text)
    return [dst / "report.md"] + written


def export_results(out: Path, dest: Path) -> list[Path]:
    """Write the committed results of the evaluation folder ``out`` under ``dest`` (layout in the module's
    docstring); returns the files written."""
    from eval.report import rule_folders

    out, dest = Path(out), Path(dest)
    folders = rule_folders(out)
    if not folders:
        raise FormatError(out / "results", "no results files: run the evaluation first")
    loaded = {rule: load_results(Path(f) / "results") for rule, f in folders.items()}
    written: list[Path] = []
    modes = set()
    for rule, folder in folders.items():
        summary = evaluation_summary(folder, versus={r: v for r, v in loaded.items() if r != rule})
        modes.add(summary["mode"])
        target = dest / str(summary["mode"]) / rule
        fileio.write_json(target / "summary.json", summary)
        written += [target / "summary.json"] + _copy_report(Path(folder), target)
        agreement = read_agreement(Path(folder))
        if agreement is not None:  # a live run's comparison with the cached run of the same starts
            fileio.write_json(target / AGREEMENT_FILE, agreement)
            written.append(target / AGREEMENT_FILE)
    if len(folders) > 1:
        if len(modes) != 1:
            raise FormatError(out, f"the stop rules' folders ran different perception modes ({sorted(modes)})")
        written += _copy_report(out, dest / modes.pop())
    return written
