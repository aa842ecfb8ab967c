"""Does the stop rule tell the truth on today's scenes? The paper's Figure 4 protocol, tuned on val, told on test.

Runs ``policy.camera_uncertainty.analysis`` twice on a built acl-synthetic dataset:

1. on the **validation** split with the tuning grid (``--grid``): which rule of the grid the choice criterion
   (``analysis_stats.choose_from_grid``: highest 5/5 recall whose 5/5 precision has a 95 % Wilson lower bound
   of at least 94 %) picks, and whether it is the shipped ``ambiguity`` rule's setting;
2. on the **test** split (with the paper's ICP on every 10th sample): the precision and recall at 5 cm / 5 deg
   and 20 / 20 of the paper's rule (U_cu < 5 / 5 alone) and of the shipped rule, which no test number chose.

Only complete scenes count (``analysis.test_scenes``): the settings list them. Environment:
``ACL_BENCH_DATA`` (default ``data/acl-synthetic``), ``ACL_BENCH_STOP_VAL_SAMPLES`` (default 3000),
``ACL_BENCH_STOP_TEST_SAMPLES`` (default 4500), ``ACL_BENCH_STOP_WORK`` (where the per-sample rows are
cached, so a rerun computes only missing samples; default ``reports/bench-stop-rule``),
``ACL_BENCH_WORKERS`` (default 2).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from aclkit.recipe import REPO_ROOT

SHIPPED = "ambiguity"  # the environment's default rule (policy.agent.env.EnvConfig.stop_rule)
GRID_KEYS = ("min_reference_overlap", "min_source_overlap", "refine", "check_rivals", "rival_factor")


def _rule_setting(rules: dict[str, Any], name: str) -> dict[str, Any]:
    r = rules[name]
    return {"min_reference_overlap": r["min_reference_overlap"], "min_source_overlap": r["min_source_overlap"],
            "refine": r["refine"] is not None, "check_rivals": r["check_rivals"], "rival_factor": r["rival_factor"]}


def run() -> dict:
    from policy.camera_uncertainty.analysis import AnalysisSettings, run_analysis

    data = Path(os.environ.get("ACL_BENCH_DATA", REPO_ROOT / "data" / "acl-synthetic"))
    work = Path(os.environ.get("ACL_BENCH_STOP_WORK", REPO_ROOT / "reports" / "bench-stop-rule"))
    workers = int(os.environ.get("ACL_BENCH_WORKERS", "2"))
    n_val = int(os.environ.get("ACL_BENCH_STOP_VAL_SAMPLES", "3000"))
    n_test = int(os.environ.get("ACL_BENCH_STOP_TEST_SAMPLES", "4500"))
    val = run_analysis([data], n_val, work / "val", AnalysisSettings(paper_every=0), workers, split="val", grid=True)
    test = run_analysis([data], n_test, work / "test", AnalysisSettings(paper_every=10), workers, split="test",
                        tuning=work / "val" / "stop_rule.json")
    metrics: dict[str, dict[str, Any]] = {}

    def put(name: str, value: Any, unit: str) -> None:
        metrics[name] = {"value": round(value, 4) if isinstance(value, float) else value, "unit": unit}

    for rule in ("paper", SHIPPED):
        for t in ("5/5", "20/20"):
            s = test["overall"]["rules"][rule][t]
            tag = f"{rule}_{t.replace('/', '_')}"
            put(f"test_{tag}_precision", 100.0 * s["precision"] if s["precision"] is not None else None,
                f"% of the test samples the rule calls within {t} that are")
            put(f"test_{tag}_recall", 100.0 * s["recall"] if s["recall"] is not None else None,
                f"% of the test samples truly within {t} that the rule calls within")
            put(f"test_{tag}_claimed", int(s["claimed_within"]), "samples called within")
    shipped = _rule_setting(test["settings"]["rules"], SHIPPED)
    choice = val.get("grid_choice")
    chosen = {k: choice["chosen"][k] for k in GRID_KEYS} if choice else None
    put("val_grid_rules_qualifying", int(choice["qualifying"]) if choice else 0,
        "grid rules whose 5/5 precision has a 95 % Wilson lower bound >= 94 % on val")
    if choice:
        put("val_choice_is_shipped_rule", int(chosen == shipped),
            "1: the validation split's grid choice is the shipped rule's setting")
        c = choice["chosen"]["5/5"]["overall"]
        put("val_choice_precision", 100.0 * c["precision"], "% at 5/5 on val (the chosen grid rule)")
        put("val_choice_recall", 100.0 * c["recall"], "% at 5/5 on val (the chosen grid rule)")
    grid = val["rule_grid"]
    top = max(grid, key=lambda e: (e["5/5"]["overall"]["precision"] or 0.0, e["5/5"]["overall"]["recall"] or 0.0))
    put("val_grid_best_precision", 100.0 * top["5/5"]["overall"]["precision"],
        "% at 5/5 on val, the most precise rule of the grid")
    put("val_grid_best_precision_recall", 100.0 * top["5/5"]["overall"]["recall"], "% at 5/5 on val, that rule")
    v = val["overall"]["rules"][SHIPPED]["5/5"]
    put("val_shipped_precision", 100.0 * v["precision"] if v["precision"] is not None else None,
        "% at 5/5 on val, the shipped rule")
    put("val_shipped_recall", 100.0 * v["recall"] if v["recall"] is not None else None,
        "% at 5/5 on val, the shipped rule")
    put("test_samples", int(test["overall"]["samples"]), "samples")
    put("val_samples", int(val["overall"]["samples"]), "samples")
    put("test_scenes", len(test["settings"]["scenes"]), "scenes")
    put("val_scenes", len(val["settings"]["scenes"]), "scenes")
    return {"name": "stop_rule_figure4", "metrics": metrics,
            "settings": {"data": str(data), "val_scenes": val["settings"]["scenes"],
                         "test_scenes": test["settings"]["scenes"], "shipped_rule": SHIPPED,
                         "shipped_setting": shipped, "val_grid_choice": choice and {**choice, "chosen": chosen},
                         "val_grid_most_precise": {k: top[k] for k in GRID_KEYS},
                         "rules": test["settings"]["rules"], "seed": test["settings"]["seed"],
                         "paper": test["settings"]["paper"]},
            "test": {k: v for k, v in test.items() if k not in ("settings", "train_tuning")},
            "val": {k: v for k, v in val.items() if k not in ("rule_grid", "settings")}}
