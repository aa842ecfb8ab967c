"""``make eval`` / ``aclkit eval`` / ``python -m eval.cli``: run the protocol and write the report.

    make eval DATA=data/mini METHODS=all OUT=reports/2025-01-01

runs every method on every test scene of the dataset that has its
uncertainty outputs, from its stored test starts, and writes
``OUT/report.html``, ``OUT/report.md``, ``OUT/metrics.json`` and CSV files
(``eval.report``). Reruns resume: finished results files are reused, and
changing a setting recomputes only what it affects. ``--sparse`` also runs
the named methods on the scenes' sparse variants (``eval.variants``; built
once under ``--variants``, which takes the uncertainty stage's time again
per scene).

``--stop-rule ambiguity,paper`` (or ``both``: the default rule and the paper's) runs every method under
each rule, each in its own folder ``OUT/<rule>/`` (results, run record, that rule's report), and writes
``OUT/report.*`` with the rules side by side in Tables 1 and 2 (their paired difference per method). One
rule writes into ``OUT`` itself, as before; a folder holds one rule only (a run with another rule into a
folder that has results of one is refused, so no table ever mixes them). ``--summary-out DIR`` then writes
the committed form (``eval.results_summary``): ``DIR/<mode>/<rule>/summary.json`` and the reports' Markdown.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path
from typing import Any

from aclkit import fileio
from aclkit.recipe import SPLITS
from aclkit.fileio import FormatError
from aclkit.scene_format import read_build_failure

log = logging.getLogger("aclkit.eval")

DEFAULT_SPARSE = "camera-descent-t1,camera-descent-t2,scene-descent,learned"  # the paper's sparse-data table


def default_out() -> Path:
    return Path("reports") / time.strftime("%Y-%m-%d")


def missing_scene_notes(data: Path, present: set[str], split_name: str = "test") -> list[str]:
    """Report notes on the ``split_name`` scenes of ``data`` not in ``present``, and why a failed build stopped."""
    split = list((fileio.read_yaml(data / "splits.yaml") or {}).get(split_name) or [])
    skipped = [s for s in split if s not in present]
    if not skipped:
        return []
    notes = [f"{len(skipped)} of the {len(split)} {split_name} scenes of {data} have no uncertainty outputs yet and "
             f"are not in this report: {', '.join(skipped)}."]
    failed = {s: read_build_failure(data / "scenes" / s) for s in skipped}
    return notes + [f"The build of {s} failed at {why} (its partial folder waits for a rerun)."
                    for s, why in failed.items() if why]


def parse_stop_rules(text: str | None) -> list[str]:
    """``--stop-rule``: one rule, a comma list, or ``both`` (the environment's default rule and ``paper``), in the
    order given (the first is the report's primary rule); [] for the default alone. Unknown rules: ValueError."""
    from policy.agent.env import STOP_RULES, EnvConfig

    if not text:
        return []
    default = EnvConfig().stop_rule
    names = [default, "paper"] if text.strip() == "both" else [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in STOP_RULES]
    if unknown:
        raise ValueError(f"unknown stop rule(s) {', '.join(unknown)}; known: {', '.join(STOP_RULES)}, both")
    return list(dict.fromkeys(names))


def with_stop_rule(config, rule: str | None):
    """``config`` running ``rule``: no override for the default rule, so its settings keys (and finished results)
    are those of a run that named no rule."""
    from policy.agent.env import EnvConfig

    overrides = tuple((k, v) for k, v in config.env_overrides if k != "stop_rule")
    if rule and rule != EnvConfig().stop_rule:
        overrides += (("stop_rule", rule),)
    return dataclasses.replace(config, env_overrides=overrides)


def evaluate_rules(data: Path, methods: str, out: Path, config, rules: list[str], max_scenes: int | None = None,
                   sparse: str = "", variants: Path | None = None, frames: bool = True,
                   progress: bool = True) -> dict[str, Any]:
    """``evaluate`` under each stop rule into ``out/<rule>/``, then the report with the rules side by side in
    ``out``. Returns the run facts by rule and the combined report's paths."""
    from eval.report import write_report

    out = Path(out)
    if (out / "results").is_dir() and any((out / "results").glob("*/*/*.jsonl")):
        raise ValueError(f"{out} holds the results of a single-rule run: give several rules another --out "
                         f"(each rule gets its own folder {out}/<rule>/)")
    facts = {rule: evaluate(data, methods, out / rule, with_stop_rule(config, rule), max_scenes, sparse, variants,
                            frames, progress) for rule in rules}
    fileio.write_json(out / "run.json", {"stop_rules": rules, "folders": {rule: rule for rule in rules}})
    paths = write_report(out, frames=frames, notes=facts[rules[0]].get("notes"),
                         rules={rule: out / rule for rule in rules})
    return {"rules": facts, "report": {k: str(v) for k, v in paths.items()},
            "episodes_run": sum(f["episodes_run"] for f in facts.values()),
            "units_skipped": sum(f["units_skipped"] for f in facts.values()),
            "wall_s": sum(f["wall_s"] for f in facts.values()), "workers": facts[rules[0]]["workers"],
            "ray_address": facts[rules[0]].get("ray_address")}


def evaluate(data: Path, methods: str, out: Path, config=None, max_scenes: int | None = None,
             sparse: str = "", variants: Path | None = None, frames: bool = True,
             progress: bool = True) -> dict[str, Any]:
    """The whole evaluation: run (or resume) every results file, then write the report. Returns run facts."""
    from eval import methods as M
    from eval.protocol import EvalConfig, dataset_scenes, env_config, plan_units, results_stop_rules, run_units
    from eval.report import write_report
    from eval.variants import sparse_variant

    config = config or EvalConfig()
    data, out = Path(data), Path(out)
    rule = env_config(config, "random").stop_rule
    held = results_stop_rules(out / "results") - {rule}
    if held:
        raise ValueError(f"{out / 'results'} holds results of stop rule {', '.join(sorted(held))}, this run uses "
                         f"{rule!r}: use another --out, or --stop-rule {','.join(sorted(held | {rule}))} into a "
                         f"new folder (one folder per rule)")
    scenes = dataset_scenes(data, config.split, max_scenes)
    if not scenes:
        raise FormatError(data, f"no {config.split} scene with uncertainty outputs (run `make dataset` with the "
                                f"'uncertainty' stage first)")
    names = M.expand(methods)
    if not names:
        raise ValueError("no method to evaluate")
    t0 = time.perf_counter()
    results = out / "results"
    units = plan_units({"dense": scenes}, names, config, results)
    sparse_names = [n for n in M.expand(sparse) if n in names] if sparse else []
    variant_s = 0.0
    notes = []
    if not max_scenes:
        notes += missing_scene_notes(data, {sid for sid, _ in scenes}, config.split)
    notes += built_unlike_default(scenes)
    if sparse_names:
        root = Path(variants) if variants else Path("reports") / ".variants" / data.resolve().name
        t1 = time.perf_counter()
        sparse_scenes = []
        for sid, d in scenes:
            try:
                sparse_scenes.append((sid, sparse_variant(d, root, workers=config.workers or None)))
            except (FormatError, RuntimeError) as e:
                log.warning("%s: no sparse variant (%s)", sid, e)
                notes.append(f"{sid}: no sparse-stream variant ({e}).")
        variant_s = time.perf_counter() - t1
        if sparse_scenes:
            units += plan_units({"sparse": sparse_scenes}, sparse_names, config, results,
                                starts_from=dict(scenes))
    facts = run_units(units, config, results, progress=progress)
    facts.update({"variants_s": variant_s, "total_s": time.perf_counter() - t0, "data": str(data),
                  "scenes": [s for s, _ in scenes], "methods": names, "sparse_methods": sparse_names,
                  "config": _jsonable(dataclasses.asdict(config))})
    facts["history"] = run_history(out / "run.json", facts)
    fileio.write_json(out / "run.json", facts)
    paths = write_report(out, frames=frames, notes=notes)
    facts["report"] = {k: str(v) for k, v in paths.items()}
    facts["notes"] = notes
    return facts


def run_history(run_file: Path, facts: dict[str, Any]) -> list[dict[str, Any]]:
    """The earlier runs' summaries from ``run_file`` plus this one's, if it computed anything.

    A report built up scene by scene (``make eval`` after each new scene) then still says what all of
    its results cost in wall time, not only the last run's.
    """
    history = []
    if run_file.is_file():
        try:
            history = list(fileio.read_json(run_file).get("history") or [])
        except (FormatError, AttributeError):
            log.warning("%s: unreadable, the run history starts again", run_file)
    if facts["units_run"]:
        history.append({"date": time.strftime("%Y-%m-%dT%H:%M:%S"), "wall_s": round(facts["wall_s"], 1),
                        "workers": facts["workers"], "episodes_run": facts["episodes_run"],
                        "units_run": facts["units_run"], "scenes": len(facts["scenes"])})
    return history


def built_unlike_default(scenes: list[tuple[str, Path]]) -> list[str]:
    """Report notes for scenes whose manifest lacks a stage a default ``make dataset`` runs.

    Such a scene was built by an older toolkit or with an explicit ``--stages``: without "shade", say,
    its lattice frames show the unlit albedo, and its numbers are not comparable with a default build's.
    """
    from aclkit.stages import lacking_default_stages

    notes = []
    for sid, d in scenes:
        lacking = lacking_default_stages(d)
        if lacking:
            notes.append(f"{sid} was built without the {', '.join(lacking)} stage(s) of a default `make dataset`: "
                         f"its numbers are not comparable with those of a default build (rerun `make dataset`).")
    return notes


def _jsonable(obj: Any) -> Any:
    import json

    return json.loads(json.dumps(obj, default=str))


def add_arguments(s: argparse.ArgumentParser) -> None:
    s.add_argument("--data", default="data/mini", help="dataset folder (default: data/mini)")
    s.add_argument("--methods", default="all",
                   help="comma list of methods, or 'all' (default): no-movement, no-movement-scr, turn-around, "
                        "camera-descent-t1, camera-descent-t2, scene-descent, scene-descent-plan-once, random, markov, "
                        "active-markov, anl, learned:<name>, learned-sampled:<name>")
    s.add_argument("--out", default=None, help="report folder (default: reports/<date>)")
    s.add_argument("--split", choices=list(SPLITS), default="test",
                   help="the split evaluated (default test: final numbers only; tune on val)")
    s.add_argument("--scenes", type=int, default=None, help="only the first N scenes of the split")
    s.add_argument("--starts", type=int, default=None, help="only the first N stored test starts per scene")
    s.add_argument("--workers", type=int, default=0, help="processes (default 0: one per core; 1: in this process)")
    s.add_argument("--ray-address", default=None,
                   help="run the episode chunks on this Ray cluster (default: RAY_ADDRESS if set; 'local' starts "
                        "a private one); OUT must then be on storage every node sees")
    s.add_argument("--mode", choices=["cached", "live"], default="cached",
                   help="perception: the scene's pose lattice (cached, default) or render + localise + ICP (live)")
    s.add_argument("--revisits", choices=["frozen", "live"], default="frozen",
                   help="cached mode: a lattice frame read again in an episode gives the lattice's frozen draw "
                        "again (frozen, default) or is perceived live at the true pose (live: episode lengths "
                        "then match live mode's, at about live mode's cost for walking methods; docs/results.md)")
    s.add_argument("--max-steps", type=int, default=100, help="step limit (default 100, the paper's)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--stop-rule", default=None,
                   help="the environment's stop rule, policy.agent.env.STOP_RULES (default: EnvConfig's, 'ambiguity'; "
                        "'ambiguity-motion' also asks the next frame to agree with the action; 'paper': U_cu alone); "
                        "a comma list, or 'both' (the default and 'paper'), runs each into OUT/<rule>/ and sets them "
                        "side by side in OUT/report.html")
    s.add_argument("--versus-cached", default=None,
                   help="with --mode live: the cached evaluation folder of the same starts (same --stop-rule); "
                        "writes OUT[/<rule>]/live_vs_cached.json, the report's live-against-cached table")
    s.add_argument("--summary-out", default=None,
                   help="also write the committed results there: <dir>/<mode>/<rule>/summary.json and the "
                        "reports' Markdown (eval.results_summary), e.g. results/<dataset>")
    s.add_argument("--sparse", default="", help=f"methods also run on the sparse-stream variants ('default': "
                                                f"{DEFAULT_SPARSE}; default: none)")
    s.add_argument("--variants", default=None, help="where sparse variants are built (default: "
                                                    "reports/.variants/<dataset>)")
    s.add_argument("--no-frames", action="store_true", help="skip the first-person frame pictures")
    s.add_argument("--report-only", action="store_true", help="only rewrite the report from OUT/results")


def cmd_eval(args: argparse.Namespace) -> int:
    """Run the evaluation protocol on a dataset's test split and write the report."""
    from eval.protocol import EvalConfig
    from eval.report import rule_folders, write_report

    out = Path(args.out) if args.out else default_out()
    try:
        if args.report_only:
            folders = rule_folders(out)
            if len(folders) > 1:  # each rule's own report, then the one with the rules side by side
                for folder in folders.values():
                    write_report(folder, frames=not args.no_frames)
            paths = write_report(out, frames=not args.no_frames, rules=folders or None)
            print(f"report: {paths['html']}")
            return _export(out, args.summary_out)
        rules = parse_stop_rules(args.stop_rule)
        if args.versus_cached and args.mode != "live":
            raise ValueError("--versus-cached compares a live run with a cached one: give --mode live")
        config = EvalConfig(mode=args.mode, revisits=args.revisits, max_steps=args.max_steps, seed=args.seed,
                            workers=args.workers,
                            ray_address=args.ray_address, max_starts=args.starts, split=args.split)
        sparse = DEFAULT_SPARSE if args.sparse == "default" else ("" if args.sparse in ("", "none") else args.sparse)
        variants = Path(args.variants) if args.variants else None
        if len(rules) > 1:
            facts = evaluate_rules(Path(args.data), args.methods, out, config, rules, args.scenes, sparse, variants,
                                   frames=not args.no_frames)
        else:
            facts = evaluate(Path(args.data), args.methods, out, with_stop_rule(config, rules[0] if rules else None),
                             args.scenes, sparse, variants, frames=not args.no_frames)
        if args.versus_cached:
            compare_with_cached(out, Path(args.versus_cached), frames=not args.no_frames)
    except (FormatError, ValueError) as e:
        log.error("%s", e)
        return 2
    where = f"Ray at {facts['ray_address']}" if facts.get("ray_address") else f"{facts['workers']} worker(s)"
    print(f"{facts['episodes_run']} episodes run ({facts['units_skipped']} results files reused) in "
          f"{facts['wall_s']:.1f} s on {where}")
    print(f"report: {facts['report']['html']}")
    return _export(out, args.summary_out)


def compare_with_cached(out: Path, cached: Path, frames: bool = True) -> list[Path]:
    """For each stop rule of the live evaluation ``out``, its agreement with the cached evaluation ``cached`` of
    that rule (``eval.mode_agreement``), then the reports again so that they show it."""
    from eval.mode_agreement import write_agreement
    from eval.report import rule_folders, write_report

    live, base = rule_folders(out), rule_folders(cached)
    missing = [rule for rule in live if rule not in base]
    if missing:
        raise FormatError(cached, f"no cached results of stop rule {', '.join(missing)} to compare the live run with")
    written = [write_agreement(folder, base[rule]) for rule, folder in live.items()]
    if len(live) > 1:
        for folder in live.values():
            write_report(folder, frames=frames)
    write_report(out, frames=frames, rules=live if len(live) > 1 else None)
    for path in written:
        print(f"live against cached: {path}")
    return written


def _export(out: Path, summary_out: str | None) -> int:
    """``--summary-out``: the committed summaries and Markdown of the evaluation in ``out``."""
    from eval.results_summary import export_results

    if not summary_out:
        return 0
    try:
        written = export_results(out, Path(summary_out))
    except (FormatError, ValueError) as e:
        log.error("%s", e)
        return 2
    for path in written:
        if path.name == "summary.json":
            print(f"summary: {path}")
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``eval`` sub-command on an argparse sub-parsers object."""
    s = subparsers.add_parser("eval", help="run the baselines / learned policies on a dataset's test split and "
                                           "write the report", description=cmd_eval.__doc__)
    add_arguments(s)
    s.set_defaults(func=cmd_eval)
    return s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.cli", description=__doc__.split("\n\n")[0])
    add_arguments(ap)
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    return cmd_eval(args)


if __name__ == "__main__":
    sys.exit(main())
