"""Why Markov localisation fails where it fails: episodes with the belief measured at every step, and ablations.

``python -m eval.markov_diagnosis --data data/acl-synthetic --scenes 1 --starts 40 --variants baseline,truth-init
--out results/markov-val`` runs the protocol's episodes (the same starts, seeds, environment and 100-step limit as
``aclkit eval``) of each variant on the *validation* split (it never runs another: it is for tuning) and
writes ``<out>/<variant>.json``: the variant, per-episode facts and their summary. At every step it measures,
against the true pose:

* ``ok``: the belief's mode (the method's answer) is within 20 cm / 90 deg (the coarse table's criterion);
* ``mass``: the belief mass on states within 20 cm / 90 deg of the truth (what a correct answer can draw on);
* ``rank``: the fraction of states believed more than the truth state (the state of the grid cell holding the
  true position and the heading bin nearest its yaw; ``cell_missing`` counts steps where that cell is no state);
* ``gap``: the truth state's tempered scan log-likelihood minus the best state's (0: the scan alone ranks it
  first; very negative: the sensor model or the map rejects the truth);
* ``map_rays``: the fraction of the scan's rays more than 3 sigma from the scan ray-cast at the *exact* true pose
  into the variant's map (the map's own error, not discretisation).

Variants (``VARIANTS``) change one thing each: the Markov settings, the map the expected scans come from
(``model``: the scene model D_scene, what the method knows; ``world``: the lit world mesh the sensor sees, an
oracle map), the initial belief (``truth``: the coarse neighbourhood of the start pose, a tracking test) or the
environment (motion noise off). Failures at the last step are split into ``near`` (the mode within 1 m of the
truth: tracking or discretisation) and ``far`` (elsewhere: a look-alike place or a lost track).
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import functools
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from aclkit import fileio
from aclkit.conventions import PlanarPose, world_from_cam_planar
from aclkit.recipe import coerce_option
from aclkit.scene_format import SceneLayout
from eval.markov import BumpModel, MarkovConfig, MarkovLocalisation, StateSpace, UnknownRays, build_state_space

COARSE_M = 0.20
COARSE_RAD = math.radians(90.0)


class MapSource(enum.StrEnum):
    """The mesh the expected scans are ray-cast into."""

    MODEL = "model"  # the scene model D_scene: what the method knows
    WORLD = "world"  # the lit world mesh the sensor sees: an oracle map


class InitialBelief(enum.StrEnum):
    UNIFORM = "uniform"  # the start pose is unknown (the protocol's)
    TRUTH = "truth"  # all mass on the states within 20 cm / 90 deg of the start pose: a tracking test


@dataclass(frozen=True)
class Variant:
    name: str
    config: dict[str, Any] = field(default_factory=dict)  # MarkovConfig fields replaced
    map: MapSource = MapSource.MODEL
    init: InitialBelief = InitialBelief.UNIFORM
    env: dict[str, Any] = field(default_factory=dict)  # EnvConfig / motion fields replaced

    def __post_init__(self) -> None:
        coerce_option(self, "map", MapSource)
        coerce_option(self, "init", InitialBelief)
        self.markov_config(False)  # a MarkovConfig field of the wrong value fails here, before any episode

    def markov_config(self, active: bool) -> MarkovConfig:
        return dataclasses.replace(MarkovConfig(active=active), **self.config)


def _variants() -> dict[str, Variant]:
    v = [Variant("baseline"), Variant("truth-init", init=InitialBelief.TRUTH),
         Variant("world-map", map=MapSource.WORLD),
         Variant("world-map-truth-init", map=MapSource.WORLD, init=InitialBelief.TRUTH),
         *(Variant(f"unknown-{u}", {"unknown": u}) for u in UnknownRays),
         *(Variant(f"bump-{b}", {"bump_model": b}) for b in BumpModel),
         Variant("no-motion-noise", env={"sigma_position_m": 0.0, "sigma_yaw_deg": 0.0})]
    v += [Variant(f"cell-{c:g}", {"cell_m": c}) for c in (0.1, 0.15, 0.25, 0.3)]
    v += [Variant(f"temp-{t:g}", {"temperature": t}) for t in (0.02, 0.05, 0.1, 0.5, 1.0)]
    v += [Variant(f"yaw-{k}", {"yaw_bins": k}) for k in (12, 36, 48)]
    v += [Variant(f"width-{w}", {"scan_width": w}) for w in (8, 16, 64)]
    v += [Variant(f"outlier-{o:g}", {"outlier": o}) for o in (0.05, 0.5)]
    v += [Variant(f"sigma-{s:g}", {"sigma_m": s}) for s in (0.05, 0.3)]
    return {x.name: x for x in v}


VARIANTS = _variants()


def parse_variant(text: str) -> Variant:
    """A named variant, or ``name:key=value,key=value`` (MarkovConfig fields; ``map=world``, ``init=truth``)."""
    if ":" not in text:
        if text not in VARIANTS:
            raise SystemExit(f"unknown variant {text!r}; known: {', '.join(VARIANTS)} or name:key=value,...")
        return VARIANTS[text]
    name, _, spec = text.partition(":")
    base = VARIANTS.get(name.split("+")[0], Variant(name))
    cfg, env = dict(base.config), dict(base.env)
    vmap, init = base.map, base.init
    names = {f.name for f in dataclasses.fields(MarkovConfig)}
    for item in filter(None, spec.split(",")):
        k, _, val = item.partition("=")
        if k == "map":
            vmap = val
        elif k == "init":
            init = val
        else:
            try:
                value = json.loads(val.lower() if val in ("True", "False") else val)
            except json.JSONDecodeError:
                value = val  # a string setting
            (cfg if k in names else env)[k] = value
    return Variant(name, cfg, vmap, init, env)


@functools.lru_cache(maxsize=4)
def _space(scene_dir: str, intr, motion, config: MarkovConfig, which: MapSource) -> StateSpace:
    from aclkit.scene_format import read_traversable_map

    from policy.scene.renderer import scene_mesh_for_rendering

    layout = SceneLayout(scene_dir)
    mesh = None if which is MapSource.MODEL else str(scene_mesh_for_rendering(scene_dir))
    return build_state_space(scene_dir, read_traversable_map(layout.traversable_map), intr, motion, config, mesh)


@functools.lru_cache(maxsize=4)
def _raycaster(scene_dir: str, which: MapSource):
    import open3d as o3d

    from policy.scene.model import MESH_NAME, read_mesh
    from policy.scene.renderer import scene_mesh_for_rendering

    layout = SceneLayout(scene_dir)
    path = layout.scene_model / MESH_NAME if which is MapSource.MODEL else scene_mesh_for_rendering(scene_dir)
    mesh = read_mesh(path)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


class DiagnosedMarkov(MarkovLocalisation):
    """Markov localisation of a variant that measures its belief against the truth at every step."""

    def __init__(self, variant: Variant, active: bool):
        super().__init__(variant.markov_config(active), ("active-markov" if active else "markov"))
        self.variant = variant
        self.trace: list[dict[str, float]] = []

    def _state_space(self, data, motion):
        return _space(str(data.root), data.intr, motion, self.config, self.variant.map)

    def _ok_mask(self, x: float, y: float, yaw: float) -> np.ndarray:
        sp = self.space
        near = np.hypot(sp.positions[:, 0] - x, sp.positions[:, 1] - y) < COARSE_M
        dyaw = np.abs(np.remainder(sp.yaws - yaw + math.pi, 2 * math.pi) - math.pi) < COARSE_RAD
        return (near[:, None] & dyaw[None, :]).reshape(-1)

    def _truth_state(self, x: float, y: float, yaw: float) -> tuple[int, bool]:
        sp, cfg = self.space, self.config
        ox, oy = self._scene.tmap.origin
        if not hasattr(sp, "_cell_lookup"):
            ij = np.floor((sp.positions - [ox, oy]) / cfg.cell_m).astype(np.int64)
            sp._cell_lookup = {(int(i), int(j)): n for n, (i, j) in enumerate(ij)}
        key = (int(math.floor((x - ox) / cfg.cell_m)), int(math.floor((y - oy) / cfg.cell_m)))
        c = sp._cell_lookup.get(key)
        missing = c is None
        if missing:
            c = int(np.argmin(np.hypot(sp.positions[:, 0] - x, sp.positions[:, 1] - y)))
        k = int(round(yaw / (2 * math.pi / len(sp.yaws)))) % len(sp.yaws)
        return c * len(sp.yaws) + k, missing

    def _initial_prior(self, info):
        if self.variant.init is InitialBelief.UNIFORM:
            self.trace = []
            return super()._initial_prior(info)
        self.trace = []
        ok = self._ok_mask(*info["pose"]).astype(float)
        return ok / ok.sum()

    def _map_rays(self, pose: PlanarPose, scan: np.ndarray) -> float:
        import open3d as o3d

        sp, cfg = self.space, self.config
        wfc = world_from_cam_planar(pose)
        dirs = sp.scan_intr.pixel_rays()[sp.scan_row, sp.scan_cols] @ wfc[:3, :3].T
        rays = np.concatenate([np.repeat(wfc[None, :3, 3], len(dirs), 0), dirs], 1).astype(np.float32)
        t = _raycaster(str(self._scene.root), self.variant.map).cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        exp = np.where(np.isfinite(t), np.minimum(t, cfg.max_range_m), cfg.max_range_m)
        sigma = cfg.sigma_m + cfg.sigma_per_m * exp
        return float((np.abs(exp - scan) > 3 * sigma).mean())

    def estimate(self, info):
        x, y, yaw = (float(v) for v in info["pose"])
        b = self.belief
        mode = int(np.argmax(b))
        ok = self._ok_mask(x, y, yaw)
        truth, missing = self._truth_state(x, y, yaw)
        mp = self.space.pose(mode)
        self.trace.append({
            "ok": bool(ok[mode]), "mass": float(b[ok].sum()), "rank": float((b > b[truth]).mean()),
            "missing": missing, "gap": float(self.loglik[truth] - self.loglik.max()),
            "mode_gap": float(self.loglik[truth] - self.loglik[mode]),
            "mode_dist": float(math.hypot(mp.x - x, mp.y - y)),
            "map_rays": self._map_rays(PlanarPose(x, y, yaw), self._scan(info)),
            "collided": bool(info.get("collided", False)),
        })
        return super().estimate(info)


# ---------------------------------------------------------------------- runs


def _episode_facts(trace: list[dict[str, float]], ep) -> dict[str, Any]:
    ok = np.array([t["ok"] for t in trace])
    run, best = 0, 0
    for v in ok:
        run = run + 1 if v else 0
        best = max(best, run)
    last = trace[-1]
    return {
        "start": ep.start_index, "final_ok": bool(ep.steps[-1].coarse_success),
        "final_cm": round(float(ep.steps[-1].error_cm), 1), "final_deg": round(float(ep.steps[-1].error_deg), 1),
        "ever_ok": bool(ok.any()), "first_ok": int(np.argmax(ok)) if ok.any() else None,
        "frac_ok": round(float(ok.mean()), 3), "longest_ok_run": best,
        "lost": bool(best >= 10 and not ok[-1]),
        "final_mass": round(last["mass"], 4), "final_rank": round(last["rank"], 5),
        "final_mode_dist_m": round(last["mode_dist"], 3), "final_mode_gap": round(last["mode_gap"], 2),
        "mean_gap": round(float(np.mean([t["gap"] for t in trace])), 3),
        "gap_below_-3": round(float(np.mean([t["gap"] < -3 for t in trace])), 3),
        "cell_missing": int(sum(t["missing"] for t in trace)),
        "map_rays": round(float(np.mean([t["map_rays"] for t in trace])), 4),
        "collisions": int(sum(t["collided"] for t in trace)),
        "actions": [sum(s.action == a for s in ep.steps[1:]) for a in (0, 1, 2)],  # forward, left, right
    }


def summarise_variant(facts: list[dict[str, Any]], curves: dict[str, np.ndarray]) -> dict[str, Any]:
    n = len(facts)
    acc = np.array([f["final_ok"] for f in facts], float)
    fails = [f for f in facts if not f["final_ok"]]
    return {
        "episodes": n, "coarse_accuracy": round(100 * acc.mean(), 2),
        "coarse_accuracy_se": round(100 * acc.std(ddof=1) / math.sqrt(n), 2) if n > 1 else None,
        "ever_ok": round(100 * np.mean([f["ever_ok"] for f in facts]), 2),
        "lost_after_10_ok_steps": round(100 * np.mean([f["lost"] for f in facts]), 2),
        "mode_ok_mean_over_steps": round(100 * float(np.mean([f["frac_ok"] for f in facts])), 2),
        "failures_near_1m": sum(f["final_mode_dist_m"] < 1.0 for f in fails),
        "failures_far": sum(f["final_mode_dist_m"] >= 1.0 for f in fails),
        "failures_truth_scores_below_mode": sum(f["final_mode_gap"] < 0 for f in fails),
        "final_mass_mean": round(float(np.mean([f["final_mass"] for f in facts])), 4),
        "mean_truth_gap": round(float(np.mean([f["mean_gap"] for f in facts])), 3),
        "steps_truth_gap_below_-3": round(100 * float(np.mean([f["gap_below_-3"] for f in facts])), 2),
        "cell_missing_steps": int(sum(f["cell_missing"] for f in facts)),
        "map_rays_off_3sigma": round(100 * float(np.mean([f["map_rays"] for f in facts])), 2),
        "collisions_per_episode": round(float(np.mean([f["collisions"] for f in facts])), 1),
        "curve_steps": list(range(0, len(curves["ok"]), 10)),
        "curve_mode_ok": [round(100 * float(v), 1) for v in curves["ok"][::10]],
        "curve_mass": [round(float(v), 3) for v in curves["mass"][::10]],
    }


def run_variant(data: Path, variant: Variant, method: str, n_scenes: int, n_starts: int,
                scene_ids: list[str] | None = None) -> dict[str, Any]:
    from aclkit.uncertainty_format import read_test_starts
    from eval import protocol as P

    config = P.EvalConfig(split="val", env_overrides=tuple(sorted(variant.env.items())))
    scenes = P.dataset_scenes(data, "val")
    if scene_ids:
        scenes = [s for s in scenes if s[0] in scene_ids]
    scenes = scenes[:n_scenes]
    env_cfg = P.env_config(config, method)
    pol = DiagnosedMarkov(variant, active=method == "active-markov")
    facts, oks, masses = [], [], []
    t0 = time.process_time()
    for sid, sdir in scenes:
        env = P._env_for(str(sdir), env_cfg)
        for i, start in enumerate(read_test_starts(sdir)[:n_starts]):
            ep = P.run_episode(env, pol, sid, i, start, P.episode_seed(config.seed, sid, i), config.thresholds)
            f = _episode_facts(pol.trace, ep)
            f["scene"] = sid
            facts.append(f)
            oks.append([t["ok"] for t in pol.trace])
            masses.append([t["mass"] for t in pol.trace])
    width = max(len(o) for o in oks)
    pad = lambda rows: np.array([r + [r[-1]] * (width - len(r)) for r in rows], float).mean(axis=0)  # noqa: E731
    summary = summarise_variant(facts, {"ok": pad(oks), "mass": pad(masses)})
    summary["coarse_accuracy_per_scene"] = {
        sid: round(100 * float(np.mean([f["final_ok"] for f in facts if f["scene"] == sid])), 2) for sid, _ in scenes}
    return {"variant": dataclasses.asdict(variant), "method": method,
            "markov_config": dataclasses.asdict(pol.config), "split": "val",
            "scenes": [s for s, _ in scenes], "starts_per_scene": n_starts, "cpu_s": round(time.process_time() - t0, 1),
            "summary": summary, "episodes": facts}


def classify_map_rays(scene_dir: Path, poses: int, config: MarkovConfig = MarkovConfig(), seed: int = 0) -> dict:
    """How the scene model's scan differs from the world's at ``poses`` random traversable poses (yaw uniform):
    the share of rays that meet no model surface (a hole), that agree within 3 sigma, and that meet a model
    surface farther or nearer than the world's; for the farther ones, how far beyond the point where the ray
    leaves the traversable map the model's surface lies (a hole in a nearer wall seen through)."""
    import open3d as o3d

    from aclkit.scene_format import read_intrinsics, read_traversable_map
    from policy.agent.motion import MotionConfig

    layout = SceneLayout(scene_dir)
    tmap = read_traversable_map(layout.traversable_map)
    intr = read_intrinsics(layout.stream(fileio.read_json(layout.scan_plan)["stream"]) / "intrinsics.yaml")

    sp = _space(str(scene_dir), intr, MotionConfig(), config, MapSource.MODEL)
    rays_cam = sp.scan_intr.pixel_rays()[sp.scan_row, sp.scan_cols]
    model, world = _raycaster(str(scene_dir), MapSource.MODEL), _raycaster(str(scene_dir), MapSource.WORLD)
    free = tmap.cell_to_world(np.argwhere(tmap.free))
    rng = np.random.default_rng(seed)
    counts = {"hole": 0, "agree": 0, "model_farther": 0, "model_nearer": 0}
    beyond = []
    for _ in range(poses):
        x, y = free[rng.integers(len(free))]
        yaw = float(rng.uniform(-math.pi, math.pi))
        wfc = world_from_cam_planar(PlanarPose(float(x), float(y), yaw))
        dirs = rays_cam @ wfc[:3, :3].T
        rays = o3d.core.Tensor(np.concatenate([np.repeat(wfc[None, :3, 3], len(dirs), 0), dirs], 1).astype(np.float32))
        t_model = model.cast_rays(rays)["t_hit"].numpy()
        t_world = world.cast_rays(rays)["t_hit"].numpy()
        t_world = np.minimum(np.where(np.isfinite(t_world), t_world, config.max_range_m), config.max_range_m)
        c = int(np.argmin(np.hypot(sp.positions[:, 0] - x, sp.positions[:, 1] - y)))
        k = int(round(yaw / (2 * math.pi / len(sp.yaws)))) % len(sp.yaws)
        free_depth = sp.free_depth[c * len(sp.yaws) + k]
        sigma = config.sigma_m + config.sigma_per_m * t_world
        hole = ~np.isfinite(t_model)
        diff = np.minimum(np.where(hole, 0.0, t_model), config.max_range_m) - t_world
        agree = ~hole & (np.abs(diff) <= 3 * sigma)
        farther = ~hole & ~agree & (diff > 0)
        counts["hole"] += int(hole.sum())
        counts["agree"] += int(agree.sum())
        counts["model_farther"] += int(farther.sum())
        counts["model_nearer"] += int((~hole & ~agree & (diff < 0)).sum())
        beyond += list(t_model[farther] - free_depth[farther])
    n = sum(counts.values())
    return {"scene": layout.name, "poses": poses, "rays": n, "seed": seed,
            "share": {k: round(v / n, 4) for k, v in counts.items()},
            "farther_beyond_free_m_p10_p50_p90": [round(float(v), 2) for v in np.percentile(beyond, [10, 50, 90])]
            if beyond else None}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path("data/acl-synthetic"))
    ap.add_argument("--scenes", type=int, default=1, help="the first N val scenes")
    ap.add_argument("--scene-ids", default="", help="comma list of val scene ids (else the first N)")
    ap.add_argument("--starts", type=int, default=40)
    ap.add_argument("--methods", default="markov,active-markov")
    ap.add_argument("--variants", default="baseline")
    ap.add_argument("--out", type=Path, default=Path("results/markov-val"))
    ap.add_argument("--tag", default="", help="suffix of the output files (e.g. the scenes)")
    ap.add_argument("--classify-rays", type=int, default=0, metavar="POSES",
                    help="instead of episodes: classify the scene model's scan rays against the world's at POSES "
                         "random poses of each --scene-ids scene -> <out>/map-rays-<scene>.json")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    ids = [s for s in a.scene_ids.split(",") if s]
    if a.classify_rays:
        for sid in ids:
            r = classify_map_rays(a.data / "scenes" / sid, a.classify_rays)
            fileio.write_json(a.out / f"map-rays-{sid}.json", r)
            print(sid, r["share"], r["farther_beyond_free_m_p10_p50_p90"], flush=True)
        return
    for text in a.variants.split(";"):
        v = parse_variant(text)
        for method in a.methods.split(","):
            r = run_variant(a.data, v, method, a.scenes, a.starts, ids)
            name = f"{v.name}{('-' + a.tag) if a.tag else ''}-{method}.json"
            fileio.write_json(a.out / name, r)
            s = r["summary"]
            print(f"{v.name:24s} {method:14s} coarse {s['coarse_accuracy']:5.1f}% ever {s['ever_ok']:5.1f}% "
                  f"lost {s['lost_after_10_ok_steps']:5.1f}% near/far {s['failures_near_1m']}/{s['failures_far']} "
                  f"gap {s['mean_truth_gap']:.2f} map {s['map_rays_off_3sigma']:.1f}% ({r['cpu_s']} s)", flush=True)


if __name__ == "__main__":
    main()
