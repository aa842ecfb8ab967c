"""The evaluated methods by name: each a policy factory and the environment settings it runs with.

Names (``METHODS=`` of ``make eval``):

    no-movement, no-movement-scr, turn-around, camera-descent-t1, camera-descent-t2, scene-descent,
    scene-descent-plan-once, random, markov, active-markov
                                                the heuristic baselines (eval.baselines, eval.markov)
    anl                                         ANL: a policy trained on the Markov belief (eval.anl), the
                                                shipped policy/artifacts/anl.zip
    learned:<name>                              an exported PPO policy: policy/artifacts/policy-<name>.zip,
                                                or learned:<path to a .zip>; its most likely action
    learned-sampled:<name>                      the same policy, actions drawn from its distribution

``all`` expands to every baseline (ANL once ``policy/artifacts/anl.zip`` is there) plus every exported
policy found in ``policy/artifacts/``, both ways. A learned policy runs with the observation settings it
was trained with; everything else about the environment (motion, stop rule,
step limit, mode) is the protocol's and the same for every method.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aclkit import fileio
from aclkit.fileio import FormatError
from aclkit.recipe import REPO_ROOT

ARTIFACTS = REPO_ROOT / "policy" / "artifacts"
LEARNED_PREFIX = "learned:"
SAMPLED_PREFIX = "learned-sampled:"

BASELINES = ("no-movement", "no-movement-scr", "turn-around", "camera-descent-t1", "camera-descent-t2",
             "scene-descent", "scene-descent-plan-once", "random", "markov", "active-markov", "anl")
# Methods that know nothing of the camera uncertainty: they run to the step limit and answer with their belief's mode.
STEP_LIMIT_METHODS = ("markov", "active-markov", "anl")

# How each method appears in the tables, in the paper's order, and which table it belongs to.
LABELS = {
    "no-movement": "No-movement (forest)",
    "no-movement-scr": "No-movement (SCR)",
    "turn-around": "Turn-around",
    "camera-descent-t1": "Camera-descent (t+1)",
    "camera-descent-t2": "Camera-descent (t+2)",
    "scene-descent": "Scene-descent",
    "scene-descent-plan-once": "Scene-descent (plan once)",
    "random": "Random",
    "markov": "Markov Loc.",
    "active-markov": "Active Markov Loc.",
    "anl": "ANL",
}

# The paper's numbers on ACL-synthetic (Tables 1, 2 and the sparse-data table of the supplement), for shape only.
# "no-movement-scr" stands beside the paper's "No-movement (DSAC)" row (its CNN regressor; ours is our own,
# docs/regressor.md).
PAPER_FINE = {"no-movement": (9.35, 0.0), "no-movement-scr": (14.90, 0.0), "turn-around": (25.00, 12.0),
              "camera-descent-t1": (61.55, 22.90), "camera-descent-t2": (55.30, 22.60), "scene-descent": (57.65, 18.56),
              "learned": (83.05, 17.33),
              "learned-no-re-no-mcd": (67.65, 17.40), "learned-no-re-no-mwd": (66.40, 16.27),
              "learned-no-re": (72.50, 18.57), "anl": (3.25, 100.0)}
PAPER_COARSE = {"markov": (44.70, 100.0), "active-markov": (44.10, 100.0), "anl": (87.30, 100.0),
                "learned": (88.75, 17.09)}
PAPER_SPARSE = {"camera-descent-t1": (55.45, 24.17), "camera-descent-t2": (55.05, 28.15),
                "scene-descent": (19.90, 6.12), "learned": (82.00, 20.52)}


@dataclass(frozen=True)
class MethodSpec:
    name: str
    label: str
    kind: str  # "baseline" | "learned"
    policy_path: str | None = None  # learned only
    sampled: bool = False  # learned only: actions drawn from the policy's distribution

    @property
    def paper_key(self) -> str:
        """Key into the PAPER_* tables: the baseline's name, or the paper's variant the learned policy's training
        settings match ("" for a variant the paper does not report, e.g. without M_cd but with R_e)."""
        if self.kind != "learned":
            return self.name
        return config_variant(learned_config(self.policy_path))


# The paper's learned variants by the parts they keep (R_e, M_cd, M_wd): its ablations all drop R_e.
PAPER_VARIANTS = {(True, True, True): "learned", (False, True, True): "learned-no-re",
                  (False, False, True): "learned-no-re-no-mcd", (False, True, False): "learned-no-re-no-mwd"}


def paper_variant(parts: dict[str, bool]) -> str:
    """The PAPER_* key of a policy trained with these parts ("" when the paper has no such row)."""
    return PAPER_VARIANTS.get((parts["R_e"], parts["M_cd"], parts["M_wd"]), "")


def learned_parts(path: str | Path) -> dict[str, bool]:
    """Which of the paper's ablated parts a policy was trained with: the exploration reward R_e and the
    camera-/world-driven maps M_cd / M_wd (read from its training configuration, no network loaded)."""
    return config_parts(learned_config(path))


def learned_config(path: str | Path) -> dict:
    """The training configuration of an exported policy (its config.yaml) or of an SB3 checkpoint (its run's)."""
    import zipfile

    import yaml

    path = Path(path)
    cfg = None
    try:
        with zipfile.ZipFile(path) as z:
            if "config.yaml" in z.namelist():
                cfg = yaml.safe_load(z.read("config.yaml"))
    except zipfile.BadZipFile as e:
        raise FormatError(path, f"not a zip file: {e}") from e
    if cfg is None:  # an SB3 checkpoint: its run's config.yaml
        for parent in (path.parent, path.parent.parent):
            if (parent / "config.yaml").is_file():
                cfg = fileio.read_yaml(parent / "config.yaml")
                break
    if not isinstance(cfg, dict):
        raise FormatError(path, "no training configuration (config.yaml) found for this policy")
    return cfg


def config_variant(cfg: dict) -> str:
    """The PAPER_* key of a policy trained with this configuration. "" for one pre-trained by imitation of the
    oracle teacher (a ``teacher:`` block, ``policy.agent.imitation``): not the paper's recipe (PPO from scratch),
    whose own row stays beside it, so the table shows what the teacher adds."""
    return "" if cfg.get("teacher") else paper_variant(config_parts(cfg))


def config_parts(cfg: dict) -> dict[str, bool]:
    """``learned_parts`` of a training configuration (as ``policy.agent.train.config_to_dict`` writes it)."""
    env = cfg.get("env") or {}
    obs = env.get("observation") or {}
    return {"R_e": float(env.get("exploration_reward", 0.1)) > 0, "M_cd": bool(obs.get("use_camera_map", True)),
            "M_wd": bool(obs.get("use_world_map", True))}


def exported_policies(folder: Path = ARTIFACTS) -> list[Path]:
    """Exported PPO policies shipped in ``policy/artifacts/`` (``policy-<name>.zip``)."""
    return sorted(folder.glob("policy-*.zip"))


def anl_shipped() -> bool:
    """Whether the ANL checkpoint the method ``anl`` runs (``eval.anl.ARTIFACT``) is there."""
    from eval.anl import ARTIFACT

    return ARTIFACT.is_file()


def expand(names: str | list[str]) -> list[str]:
    """A comma list (or list) of method names with ``all`` expanded; unknown names raise ValueError."""
    items = [n.strip() for n in (names.split(",") if isinstance(names, str) else names) if n.strip()]
    out: list[str] = []
    learned = [prefix + p.stem.removeprefix("policy-") for p in exported_policies()
               for prefix in (LEARNED_PREFIX, SAMPLED_PREFIX)]
    for n in items:
        if n == "all":  # ANL once its checkpoint is shipped, like the exported policies
            out += [b for b in BASELINES if b != "anl" or anl_shipped()] + learned
        elif n == "learned":
            out += learned
        else:
            spec(n)  # validates
            out.append(n)
    seen: set[str] = set()
    return [n for n in out if not (n in seen or seen.add(n))]


def spec(name: str) -> MethodSpec:
    if name in BASELINES:
        return MethodSpec(name, LABELS[name], "baseline")
    if is_learned(name):
        sampled = name.startswith(SAMPLED_PREFIX)
        ref = name[len(SAMPLED_PREFIX if sampled else LEARNED_PREFIX):]
        path = Path(ref) if ref.endswith(".zip") else ARTIFACTS / f"policy-{ref}.zip"
        if not path.is_file():
            raise FormatError(path, f"method {name!r}: exported policy not found")
        stem = path.stem.removeprefix("policy-")
        cfg = learned_config(path)
        off = [k for k, on in config_parts(cfg).items() if not on]
        what = ("full" if not off else "w/o " + " & ".join(off)) + (", teacher" if cfg.get("teacher") else "") + \
            (", sampled" if sampled else "")
        return MethodSpec(name, f"Learned {stem} ({what})", "learned", str(path.resolve()), sampled)
    raise ValueError(f"unknown method {name!r}; known: {', '.join(BASELINES)}, learned:<name>, "
                     f"learned-sampled:<name>, all")


def is_learned(name: str) -> bool:
    """Whether a method name is a learned policy (either way of acting)."""
    return name.startswith((LEARNED_PREFIX, SAMPLED_PREFIX))


def make_policy(name: str):
    """A fresh policy object for ``name``."""
    from eval import baselines as b

    s = spec(name)
    if s.kind == "learned":
        from eval.learned import LearnedPolicy

        return LearnedPolicy(s.policy_path, name, sampled=s.sampled)
    if name == "no-movement":
        return b.NoMovement()
    if name == "no-movement-scr":
        return b.NoMovementSCR()
    if name == "turn-around":
        return b.TurnAround()
    if name == "camera-descent-t1":
        return b.CameraDescent(b.DescentConfig(horizon=1))
    if name == "camera-descent-t2":
        return b.CameraDescent(b.DescentConfig(horizon=2))
    if name == "scene-descent":
        return b.SceneDescent()
    if name == "scene-descent-plan-once":
        return b.SceneDescent(b.SceneDescentConfig(replan=False))
    if name == "random":
        return b.RandomPolicy()
    if name == "anl":
        from eval.anl import AnlPolicy

        return AnlPolicy()
    from eval.markov import MarkovLocalisation, MarkovConfig

    return MarkovLocalisation(MarkovConfig(active=name == "active-markov"), name)


def describe(name: str) -> dict[str, Any]:
    """The method's settings as a JSON-able record (part of the results' settings key)."""
    s = spec(name)
    out: dict[str, Any] = {"name": name, "kind": s.kind}
    if s.kind == "learned":
        out["policy_sha256"] = fileio.sha256_file(s.policy_path)
        if s.sampled:  # only then: the argmax policy's settings key stays what it was
            out["sampled"] = True
        return out
    if name == "anl":  # the checkpoint's checksum and filter settings, without loading the network
        from eval.anl import describe as describe_anl

        return {**out, **describe_anl()}
    pol = make_policy(name)
    cfg = getattr(pol, "config", None)
    if cfg is not None and dataclasses.is_dataclass(cfg):
        out["config"] = dataclasses.asdict(cfg)
    return out


def observation_config(name: str):
    """The observation settings a method needs (a learned policy: those it was trained with), or None."""
    s = spec(name)
    if s.kind != "learned":
        return None
    from eval.learned import load_cached

    return load_cached(s.policy_path).env_config.observation
