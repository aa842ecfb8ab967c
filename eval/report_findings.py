"""The report's sentences: the settings summary, missing methods, the cost, the diagnostics behind the numbers
and where we stand against the paper."""

from __future__ import annotations

import html
from typing import Any

import numpy as np

from eval import methods as M
from eval.report_metrics import TAIL_STEPS, WALL_LOOP_STEPS, false_stop_kinds
from eval.report_results import Results, headline_learned, is_sampled, label, paper_key
from eval.report_tables import fmt


def settings_summary(settings: dict[str, Any], res: Results) -> tuple[str, str]:
    th = settings.get("thresholds", {})
    n_scenes = len(res.scenes)
    per = sorted({len([e for e in eps if e.scene == s]) for eps in res.episodes.values() for s in res.scenes} - {0})
    text = (f"{n_scenes} {settings.get('split', 'test')} scene(s), {'/'.join(map(str, per))} start(s) per scene, "
            f"step limit "
            f"{settings.get('max_steps')}, perception mode '{settings.get('mode')}', seed {settings.get('seed')}. "
            f"Success: the final estimate within {th.get('fine_cm')} cm / {th.get('fine_deg')}° of the truth "
            f"(coarse: {th.get('coarse_cm')} cm / {th.get('coarse_deg')}°); #steps is averaged over the "
            f"successful episodes. Scenes: {', '.join(res.scenes)}.")
    overrides = [f"{k}={v}" for k, v in settings.get("env_overrides") or []]
    if overrides:
        text += f" Environment settings changed from the defaults: {', '.join(overrides)}."
    return text, f"<p>{html.escape(text)}</p>"


def missing_methods(dense_methods: list[str]) -> list[str]:
    lines = []
    if not any(M.is_learned(m) for m in dense_methods):
        found = M.exported_policies()
        lines.append("No learned policy in this report: " + (
            "none was requested." if found else "no exported PPO policy (policy/artifacts/policy-*.zip) exists yet; "
                                                "its rows and the ablation rows are missing, not estimated."))
    else:
        keys = {paper_key(m) for m in dense_methods}
        absent = [k for k in ("learned-no-re", "learned-no-re-no-mcd", "learned-no-re-no-mwd") if k not in keys]
        if absent:
            lines.append("Ablations without a checkpoint (rows missing, not estimated): " + ", ".join(absent) + ".")
    return lines


def cost_lines(metrics: dict[str, Any], run: dict[str, Any] | None) -> list[str]:
    """What the results cost in all, summed over their episodes (so incremental runs add up), and the runs."""
    lines = []
    for stream in sorted({r["stream"] for r in metrics["overall"]}):
        rows = [r for r in metrics["overall"] if r["stream"] == stream and r.get("cpu_s_per_episode") is not None]
        n_scenes = len({r["scene"] for r in metrics["per_scene"] if r["stream"] == stream})
        for group, keep in (("the heuristic baselines", lambda m: not M.is_learned(m)),
                            ("the learned policies", M.is_learned)):
            part = [r for r in rows if keep(r["method"])]
            if not part:
                continue
            cpu = sum(r["cpu_s_per_episode"] * r["episodes"] for r in part)
            wall = sum(r["wall_s_per_episode"] * r["episodes"] for r in part)
            lines.append(f"{stream}: {group} ({len(part)} method{'s' if len(part) > 1 else ''}, {sum(r['episodes'] for r in part)} episodes) "
                         f"took {cpu / 3600:.2f} CPU-hours summed over their episodes ({wall / 3600:.2f} "
                         f"worker-hours of wall time as run, {cpu / 60 / max(1, n_scenes):.1f} CPU-minutes "
                         f"per scene over {n_scenes}).")
    if run:
        history = run.get("history") or []
        if len(history) > 1:
            hours = sum(h["wall_s"] for h in history) / 3600
            episodes = sum(h["episodes_run"] for h in history)
            workers = "/".join(sorted({str(h["workers"]) for h in history}))
            lines.append(f"The results came from {len(history)} runs, together {hours:.2f} hours of wall time "
                         f"({episodes} episodes; worker processes: {workers}).")
        lines.append(f"Last run: {run.get('episodes_run', 0)} episodes in {run.get('wall_s', 0):.1f} s wall on "
                     f"{run.get('workers')} worker process(es) ({run.get('units_skipped', 0)} results files "
                     f"reused, {run.get('units_run', 0)} computed).")
    return lines


def diagnostics(res: Results, metrics: dict[str, Any]) -> list[str]:
    """Facts behind the numbers: how good the start estimates are, how often greedy descent cycles, how
    often a method pushes into walls (the ``walls`` of ``metrics``' overall rows), how far Scene-descent walks."""
    out = []
    # The relocaliser's start estimates: from any method that answers with it (not the Markov beliefs).
    any_eps = res.episodes.get(("dense", "no-movement")) or next(
        (eps for (st, m), eps in sorted(res.episodes.items()) if st == "dense" and m not in M.STEP_LIMIT_METHODS),
        [])
    if any_eps:
        first = [e.steps[0] for e in any_eps]
        near = sum(s.error_cm < 100 and s.error_deg < 30 for s in first)
        none = sum(s.estimate is None for s in first)
        out.append(f"Start frames: the relocaliser's estimate is within 1 m / 30° of the truth at {near} of "
                   f"{len(first)} test starts, missing at {none} (the starts are chosen >= 1 m from every "
                   f"well-localised position, so most start estimates are far off: Scene-descent plans from them).")
    for m in ("camera-descent-t1", "camera-descent-t2"):
        eps = res.episodes.get(("dense", m), [])
        capped = [e for e in eps if e.end_reason == "step-limit"]
        if capped:
            cyc = sum(len({(round(s.pose[0], 1), round(s.pose[1], 1)) for s in e.steps[-TAIL_STEPS:]}) <= 3
                      for e in capped)
            out.append(f"{label(m)}: {len(capped)} of {len(eps)} episodes reach the step limit; {cyc} of them spend "
                       f"their last {TAIL_STEPS} steps on at most 3 positions (greedy descent cycling between poses).")
    walls = []
    for row in metrics["overall"]:  # already in method order
        w = row["walls"]
        if row["stream"] == "dense" and w["actions"]:
            walls.append(f"{row['label']} {100 * w['blocked'] / w['actions']:.1f}% of {w['actions']} actions, "
                         f"{w['wall_loops']} wall loops in {w['capped']} capped episodes")
    if walls:
        out.append(f"Walls (actions a wall blocked; episodes at the step limit with at least {WALL_LOOP_STEPS} of "
                   f"their last {TAIL_STEPS} actions blocked): " + "; ".join(walls) + ".")
    stopping = [e for (st, m), eps in sorted(res.episodes.items()) if st == "dense" and m not in M.STEP_LIMIT_METHODS
                for e in eps]
    kinds = false_stop_kinds(stopping)
    if sum(kinds.values()):
        out.append(f"False stops by error: {kinds['far']} of {sum(kinds.values())} are at least 50 cm or 30° off "
                   f"(another place, or a symmetric view, registers as well as the truth would), {kinds['near']} "
                   f"within 20 cm / 20° (the registration settled slightly off), {kinds['between']} between.")
    eps = res.episodes.get(("dense", "scene-descent"), [])
    if eps:
        paths = [e.extra.get("path_m", 0.0) for e in eps if "path_m" in e.extra]
        planned_ok = sum(e.steps[e.extra.get("planned_at_step", 0)].error_cm < 100 for e in eps if "path_m" in e.extra)
        out.append(f"Scene-descent: {len(paths)} of {len(eps)} episodes planned a path (mean {np.mean(paths):.2f} m), "
                   f"{planned_ok} of them from an estimate within 1 m of the truth; "
                   f"{sum(e.extra.get('bumps', 0) > 0 for e in eps)} bumped into obstacles while following it.")
    return out


def gap_lines(metrics: dict[str, Any]) -> list[str]:
    """Plain sentences: each dense method's accuracy against the paper's, and the shape checks of the issue."""
    dense = {r["method"]: r for r in metrics["overall"] if r["stream"] == "dense"}
    out = []
    for m, r in dense.items():
        key = paper_key(m)
        if is_sampled(m):
            continue  # the paper's rows act on the most likely action: only those rows are set beside it
        if key in M.PAPER_FINE:
            p = M.PAPER_FINE[key][0]
            out.append(f"{label(m)}: {fmt(r['accuracy'])}% at 5 cm / 5° (paper {p:.2f}%, "
                       f"difference {r['accuracy'] - p:+.2f} points) over {r['episodes']} episodes.")
        elif key in M.PAPER_COARSE:
            p = M.PAPER_COARSE[key][0]
            out.append(f"{label(m)}: {fmt(r['coarse_accuracy'])}% at 20 cm / 90° (paper {p:.2f}%, "
                       f"difference {r['coarse_accuracy'] - p:+.2f} points).")
    stopping = [r for m, r in dense.items() if m not in M.STEP_LIMIT_METHODS]
    if stopping:
        n = sum(r["episodes"] for r in stopping)
        wrong = sum(r["outcomes"]["stopped_wrong"] for r in stopping)
        fails = sum(r["episodes"] - r["outcomes"]["success"] for r in stopping)
        out.append(f"The camera-uncertainty stop fired on a wrong estimate in {wrong} of {n} episodes "
                   f"({100 * wrong / max(1, n):.1f}%; {100 * wrong / max(1, fails):.1f}% of the failures) of the "
                   f"methods that use it (the stop rule's false positives).")
    nm = dense.get("no-movement")
    desc = [dense[m] for m in ("camera-descent-t1", "camera-descent-t2", "scene-descent") if m in dense]
    if nm and desc:
        lo = min(d["accuracy"] for d in desc)
        out.append(f"Shape: descent baselines {'all above' if lo > nm['accuracy'] else 'NOT all above'} "
                   f"No-movement ({lo:.2f}% lowest vs {nm['accuracy']:.2f}%).")
    scr = dense.get("no-movement-scr")  # the paper's "No-movement (DSAC)" row: below the descent baselines too
    if scr and desc:
        lo = min(d["accuracy"] for d in desc)
        out.append(f"Shape: descent baselines {'all above' if lo > scr['accuracy'] else 'NOT all above'} "
                   f"{label('no-movement-scr')} ({lo:.2f}% lowest vs {scr['accuracy']:.2f}%).")
    headline = headline_learned(list(dense))
    baselines = [r["accuracy"] for m, r in dense.items() if not M.is_learned(m)]
    if headline and baselines:
        best, best_base = dense[headline]["accuracy"], max(baselines)
        paired = metrics.get("learned_vs_best_baseline")
        interval = (f"; paired bootstrap over {paired['starts']} starts, 95% interval "
                    f"[{paired['ci95'][0]:+.1f}, {paired['ci95'][1]:+.1f}]" if paired else "")
        how = "sampled actions: no most-likely-action row in this report" if is_sampled(headline) else \
            "its most likely action, as the paper acts"
        out.append(f"Shape: the learned policy ({label(headline)}, {how}) is "
                   f"{'best' if best > best_base else 'NOT best'} "
                   f"({best:.2f}% vs the best baseline's {best_base:.2f}%: {best - best_base:+.2f} points"
                   f"{interval}; our goal is +20).")
    elif headline:
        out.append("Shape: no baseline in this report, so the learned policy's rank is not judged.")
    return out
