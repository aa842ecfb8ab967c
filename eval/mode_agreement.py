"""Live against cached perception: does the pose lattice stand in for rendering, localising and ICP?

Every headline table is measured in cached mode, where a pose snaps to the 25 cm / 12-heading lattice and
perception is looked up (``policy.agent.env``). ``mode_agreement`` compares a cached and a live evaluation
of the same methods on the same starts with the same seeds: per method, the accuracy of each over the
starts both ran and the paired difference (live minus cached, points) with its bootstrap 95 % interval.
A method *agrees* when that interval holds 0; a method that does not agree says the cached numbers of
that method cannot stand for live ones until the cached mode is fixed.

``aclkit eval --mode live --versus-cached <cached folder>`` writes ``<out>/live_vs_cached.json``
(``AGREEMENT_FORMAT``) and the report shows it; ``--summary-out`` commits it beside the live summaries.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from aclkit import fileio
from aclkit.fileio import FormatError
from eval.episodes import Episode, paired_difference, wilson_interval
from eval.report_results import Results, label, load_results

AGREEMENT_FORMAT = "aclkit-live-vs-cached"
AGREEMENT_VERSION = 1
AGREEMENT_FILE = "live_vs_cached.json"
# Protocol settings that may differ between the two runs: how they ran, not what they measured.
RUN_ONLY_SETTINGS = ("mode", "revisits", "workers", "ray_address", "chunk_episodes", "max_starts", "split")


def _mode(res: Results) -> str:
    modes = {str((h.get("protocol") or {}).get("mode", "cached")) for h in res.headers}
    if len(modes) != 1:
        raise FormatError(res.root or Path("."), f"results of several perception modes in one folder: "
                                                 f"{', '.join(sorted(modes))}")
    return modes.pop()


def _protocol(res: Results) -> dict[str, Any]:
    found = [{k: v for k, v in (h.get("protocol") or {}).items() if k not in RUN_ONLY_SETTINGS} for h in res.headers]
    for p in found[1:]:
        if p != found[0]:
            raise FormatError(res.root or Path("."), "results files of different protocol settings in one folder")
    return found[0] if found else {}


def _accuracy(eps: list[Episode], keys: set[tuple[str, int]], outcome: str) -> dict[str, Any]:
    chosen = [e for e in eps if (e.scene, e.start_index) in keys]
    wins = sum(bool(getattr(e, outcome)) for e in chosen)
    return {"acc": 100.0 * wins / len(chosen), "successes": wins, "ci95": wilson_interval(wins, len(chosen))}


def mode_agreement(cached: Results, live: Results) -> dict[str, Any]:
    """Per method run in both: cached and live accuracy over their common starts and the paired difference
    (live minus cached) at 5 cm / 5 deg and 20 cm / 90 deg. Raises FormatError when the folders are not a
    cached and a live run of one protocol (stop rule, step limit, seed) or share no start."""
    if _mode(cached) != "cached" or _mode(live) != "live":
        raise FormatError(live.root or Path("."), f"expected a cached and a live evaluation, got "
                                                  f"{_mode(cached)!r} and {_mode(live)!r}")
    if cached.stop_rule != live.stop_rule:
        raise FormatError(live.root or Path("."), f"stop rule {live.stop_rule!r} live, {cached.stop_rule!r} cached")
    pc, pl = _protocol(cached), _protocol(live)
    if pc != pl:
        differ = sorted(k for k in pc.keys() | pl.keys() if pc.get(k) != pl.get(k))
        raise FormatError(live.root or Path("."), f"the live and cached runs differ in protocol settings "
                                                  f"{', '.join(differ)}: not the same episodes")
    rows: dict[str, dict[str, Any]] = {}
    for method in live.methods("dense"):
        if ("dense", method) not in cached.episodes:
            continue
        a, b = live.episodes[("dense", method)], cached.episodes[("dense", method)]
        seeds_a = {(e.scene, e.start_index): e.seed for e in a}
        seeds_b = {(e.scene, e.start_index): e.seed for e in b}
        keys = {k for k in seeds_a.keys() & seeds_b.keys() if seeds_a[k] == seeds_b[k]}
        if not keys:
            continue
        pa = [e for e in a if (e.scene, e.start_index) in keys]
        pb = [e for e in b if (e.scene, e.start_index) in keys]
        row: dict[str, Any] = {"label": label(method), "starts": len(keys),
                               "scenes": sorted({s for s, _ in keys})}
        for name, outcome in (("fine", "success"), ("coarse", "coarse_success")):
            d = paired_difference(pa, pb, outcome=outcome)
            row[name] = {"cached": _accuracy(pb, keys, outcome), "live": _accuracy(pa, keys, outcome),
                         "difference": d["difference"], "ci95": d["ci95"],
                         "agree": bool(d["ci95"][0] <= 0.0 <= d["ci95"][1])}
        row["mean_steps"] = {"cached": sum(e.n_steps for e in pb) / len(pb),
                             "live": sum(e.n_steps for e in pa) / len(pa)}
        row["live_cpu_s_per_episode"] = sum(e.cpu_s for e in pa) / len(pa)
        rows[method] = row
    if not rows:
        raise FormatError(live.root or Path("."), "the live and cached runs share no method and start")
    return {"format": AGREEMENT_FORMAT, "version": AGREEMENT_VERSION, "stop_rule": live.stop_rule,
            "protocol": pl, "scenes": sorted({s for r in rows.values() for s in r["scenes"]}),
            "methods": rows, "disagree_5cm_5deg": [m for m, r in rows.items() if not r["fine"]["agree"]]}


def write_agreement(live_out: Path, cached_out: Path) -> Path:
    """``live_out/live_vs_cached.json`` from the results of the two evaluation folders (one stop rule each)."""
    live_out, cached_out = Path(live_out), Path(cached_out)
    res = {name: load_results(folder / "results") for name, folder in (("live", live_out), ("cached", cached_out))}
    for name, r in res.items():
        if not r.episodes:
            raise FormatError(r.root or Path("."), f"no {name} results files")
    record = mode_agreement(res["cached"], res["live"])
    record["cached_folder"], record["live_folder"] = str(cached_out), str(live_out)
    path = live_out / AGREEMENT_FILE
    fileio.write_json(path, record)
    return path


def read_agreement(folder: Path) -> dict[str, Any] | None:
    path = Path(folder) / AGREEMENT_FILE
    if not path.is_file():
        return None
    record = fileio.read_json(path)
    if record.get("format") != AGREEMENT_FORMAT:
        raise FormatError(path, f"format: expected {AGREEMENT_FORMAT!r}, got {record.get('format')!r}")
    return record


def agreement_table(record: dict[str, Any]) -> dict[str, Any]:
    """The report's table: per method, cached and live accuracy on the same starts and the paired difference."""
    def pct(v: float) -> str:
        return f"{v:.1f}"

    rows = []
    for r in record["methods"].values():
        f, c = r["fine"], r["coarse"]
        rows.append([r["label"], str(r["starts"]), pct(f["cached"]["acc"]), pct(f["live"]["acc"]),
                     f"{f['difference']:+.1f} [{f['ci95'][0]:+.1f}, {f['ci95'][1]:+.1f}]",
                     "yes" if f["agree"] else "no", pct(c["cached"]["acc"]), pct(c["live"]["acc"]),
                     f"{c['difference']:+.1f} [{c['ci95'][0]:+.1f}, {c['ci95'][1]:+.1f}]"])
    return {"header": ["method", "starts", "cached % (5 cm / 5°)", "live %", "live − cached [95 %]", "agree",
                       "cached % (20 cm / 90°)", "live %", "live − cached [95 %]"], "rows": rows}
