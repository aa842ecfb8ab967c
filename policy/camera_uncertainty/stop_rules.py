"""The stop rules: when may the agent stop on its current estimate?

``StopRule`` is one definition read by the environment (``policy.agent.env``, live and cached), the pose lattice and the
analysis: ``PAPER_RULE`` is the paper's (U_cu < lambda_cu); ``CHECKED_RULE``
adds the overlap check; ``AMBIGUITY_RULE`` (ours) adds to that a re-measured
U_cu on finer clouds (``REFINE_ICP``) and refuses a frame that another of the
relocaliser's hypotheses, clearly elsewhere, explains as well. Its extra
renders and registrations run only for stop candidates.
``policy.camera_uncertainty.analysis`` measures every rule's precision and recall.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aclkit.conventions import Intrinsics, pose_error
from policy.camera_uncertainty.estimator import CameraUncertaintyEstimator
from policy.camera_uncertainty.icp import CHECKED_ICP, DEFAULT_ICP, ICPConfig, Registration
from policy.camera_uncertainty.uncertainty import ICP_FAILED, LAMBDA_CU, CameraUncertainty


# ------------------------------------------------------------------ the stop rule
# The paper stops when U_cu of the estimate is within lambda_cu. Measured over
# acl-synthetic test scenes (policy/camera_uncertainty/analysis.py) that verdict is
# wrong about 15% of the time, for two reasons the rule below addresses:
# * ambiguity: in scenes whose rooms or furniture repeat, the model rendered at
#   a wrong estimate (the twin room, the table turned by 90 or 180 degrees)
#   aligns with the observation: ICP converges with a small U_cu. The
#   relocaliser then usually also proposes the right pose among its other
#   hypotheses, and that one aligns too. Two clearly different poses that both
#   explain the frame mean the frame does not tell which is right.
# * boundary noise: on the default stride-4 clouds U_cu's translation is off by
#   about 1 cm (median), so errors just above 5 cm are called within. A stop
#   candidate is measured again on stride-2 clouds (REFINE_ICP), which halves
#   that error, at a cost paid only by candidates.

# U_cu measured again for a stop candidate: the same algorithm and scales on
# pixels subsampled to fx <= 240 (a stride of 2 at 640x480).
REFINE_ICP = ICPConfig(max_focal_px=240.0)


@dataclass(frozen=True)
class RivalEvidence:
    """The ICP check of another hypothesis of the same frame.

    uncertainty: its U_cu; reference_overlap: of its registration;
    separation_deg, separation_cm: between its ICP-corrected pose and the
    judged estimate's (both ``estimate @ transform``), i.e. how far apart the
    two explanations of the frame are.
    """

    uncertainty: CameraUncertainty
    reference_overlap: float
    separation_deg: float
    separation_cm: float


@dataclass(frozen=True)
class StopEvidence:
    """What the stop rule reads for one estimate of one frame.

    uncertainty, reference_overlap, source_overlap: the estimate's U_cu and
    registration overlaps (the step's ICP configuration). refined: U_cu again
    with the rule's ``refine`` configuration; rivals: the ICP checks of the
    other hypotheses. Both None when not measured (they are measured only for
    stop candidates).
    """

    uncertainty: CameraUncertainty
    reference_overlap: float
    source_overlap: float
    refined: CameraUncertainty | None = None
    rivals: tuple[RivalEvidence, ...] | None = None


@dataclass(frozen=True)
class StopRule:
    """The stop rule: when the camera uncertainty says the estimate is right.

    The paper's rule (``PAPER_RULE``): U_cu strictly below ``cm`` and ``deg``
    (lambda_cu = 5). On top of it, each optional:

    min_reference_overlap, min_source_overlap: the estimate's registration
        must have at least these overlaps (``Registration``); 0 = no check.
    refine: a stop candidate's U_cu is measured again with this ICP
        configuration and that value must also be within the thresholds.
    check_rivals: a candidate is refused when another hypothesis of the frame
        passes the same check (converged, U_cu below ``rival_factor`` x the
        thresholds, the same overlap minimums) and its corrected pose lies more
        than ``rival_separation_cm`` or ``rival_separation_deg`` from the
        estimate's: the frame is ambiguous.
    """

    cm: float = LAMBDA_CU
    deg: float = LAMBDA_CU
    min_reference_overlap: float = 0.0
    min_source_overlap: float = 0.0
    refine: ICPConfig | None = None
    check_rivals: bool = False
    rival_factor: float = 1.0
    rival_separation_cm: float = 20.0
    rival_separation_deg: float = 20.0

    def __post_init__(self) -> None:
        if not (self.cm > 0 and self.deg > 0 and self.rival_factor > 0):
            raise ValueError("StopRule: cm, deg and rival_factor must be positive")
        for name in ("min_reference_overlap", "min_source_overlap"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"StopRule.{name} must lie in [0, 1], got {getattr(self, name)}")
        if not (self.rival_separation_cm > 0 and self.rival_separation_deg > 0):
            raise ValueError("StopRule: rival separations must be positive")

    @property
    def needs_extra(self) -> bool:
        """Whether a candidate needs more than its own registration (a refinement or the rivals' checks)."""
        return self.refine is not None or self.check_rivals

    @property
    def reads_evidence(self) -> bool:
        """Whether the rule reads more than U_cu (overlaps, refinement, rivals): the paper's rule does not."""
        return self.needs_extra or self.min_reference_overlap > 0 or self.min_source_overlap > 0

    def with_thresholds(self, cm: float, deg: float) -> StopRule:
        return dataclasses.replace(self, cm=float(cm), deg=float(deg))

    def _passes(self, u: CameraUncertainty, reference_overlap: float, source_overlap: float | None,
                factor: float = 1.0) -> bool:
        return (u.confident(factor * self.cm, factor * self.deg) and reference_overlap >= self.min_reference_overlap
                and (source_overlap is None or source_overlap >= self.min_source_overlap))

    def candidate(self, e: StopEvidence) -> bool:
        """The estimate's own check (U_cu and overlaps): only candidates need the extra evidence."""
        return self._passes(e.uncertainty, e.reference_overlap, e.source_overlap)

    def fires(self, e: StopEvidence) -> bool:
        """The verdict. Raises ValueError when a candidate lacks evidence the rule needs."""
        if not self.candidate(e):
            return False
        if self.refine is not None:
            if e.refined is None:
                raise ValueError("StopRule.fires: the rule refines candidates but no refined U_cu was measured")
            if not e.refined.confident(self.cm, self.deg):
                return False
        if self.check_rivals:
            if e.rivals is None:
                raise ValueError("StopRule.fires: the rule checks rivals but they were not measured")
            if any(self.refused_by(r) for r in e.rivals):
                return False
        return True

    def refused_by(self, r: RivalEvidence) -> bool:
        """Whether this rival makes the frame ambiguous: far from the estimate and passing the check too."""
        far = r.separation_cm > self.rival_separation_cm or r.separation_deg > self.rival_separation_deg
        # Rivals' source overlap is not recorded: the reference-overlap minimum is the gate they share.
        return far and self._passes(r.uncertainty, r.reference_overlap, None, self.rival_factor)


# The paper's rule on our ICP.
PAPER_RULE = StopRule()
# The rule of CHECKED_ICP (the reference-overlap check alone, its 0.8 read off test scenes).
CHECKED_RULE = StopRule(min_reference_overlap=CHECKED_ICP.min_reference_overlap)
# Ours (beyond the paper): the reference-overlap check, the refined U_cu and the ambiguity check. Every
# setting was chosen on the 15 acl-synthetic train scenes only (policy/camera_uncertainty/analysis.py --split train
# --grid, 3000 samples, seed 0), before any test-scene number of it was computed: of the grid (reference
# overlap 0..0.9 x source overlap 0..0.9 x refine or not x rivals off / at 1x / at 2x the thresholds) the
# rule with the highest recall at 5/5 whose train precision has a 95% Wilson lower bound >= 94% (the
# target). Train: 96.6% (366/379) at recall 65.5%, against the paper's rule 84.2% (416/494) at 74.4%.
# A source-overlap minimum only cost recall there, so it stays 0. Test numbers:
# benchmarks/results/stop_rule_figure4.json (on the rebuilt, lit scenes no grid rule reaches the criterion
# on val, so this one stays: docs/stop_rule.md).
AMBIGUITY_RULE = StopRule(min_reference_overlap=0.8, refine=REFINE_ICP, check_rivals=True)
# The rules by name (policy.agent.env.EnvConfig.stop_rule).
STOP_RULES = {"paper": PAPER_RULE, "checked": CHECKED_RULE, "ambiguity": AMBIGUITY_RULE}
# Where evidence is stored for later scoring (the analysis's rows, the pose lattice), the refined U_cu and
# the rivals are measured for every estimate with U_cu below this: any rule with thresholds up to it can
# then be decided from what is stored. The analysis measures them whatever the overlaps (it studies them);
# the pose lattice only where the reference overlap also reaches STOP_EVIDENCE_MIN_OVERLAP, the least any
# rule that reads the extra evidence asks: elsewhere no such rule can fire (about half of the candidates
# of an acl-synthetic lattice fail it; ``benchmarks/results/lattice_frame.json``).
STOP_EVIDENCE_BELOW = 20.0
STOP_EVIDENCE_MIN_OVERLAP = min(r.min_reference_overlap for r in STOP_RULES.values() if r.needs_extra)


@dataclass(frozen=True)
class StopDecision:
    """The stop rule's verdict with what it read and what the extra evidence cost (ms; 0 when none)."""

    stop: bool
    evidence: StopEvidence
    extra_ms: float


def lattice_stop_evidence(stop, node: int, heading: int, uncertainty: CameraUncertainty) -> StopEvidence:
    """``StopEvidence`` of a pose-lattice frame (``aclkit.uncertainty_format.LatticeStopEvidence``); hypothesis
    0's U_cu as stored. Refined U_cu and rivals are None where they were not measured."""
    refined = None
    if not math.isnan(float(stop.refined_deg[node, heading])):
        d, c = float(stop.refined_deg[node, heading]), float(stop.refined_cm[node, heading])
        refined = CameraUncertainty(d, c, max(d, c) < ICP_FAILED.rotation_deg)
    rivals = None
    if refined is not None:  # measured together (where not, a rule that needs them cannot fire: ``candidate``)
        rivals = []
        for r in range(stop.rival_deg.shape[2]):
            d, c = float(stop.rival_deg[node, heading, r]), float(stop.rival_cm[node, heading, r])
            if math.isnan(d):
                continue  # no such hypothesis
            rivals.append(RivalEvidence(CameraUncertainty(d, c, max(d, c) < ICP_FAILED.rotation_deg),
                                        float(stop.rival_overlap[node, heading, r]),
                                        float(stop.rival_separation_deg[node, heading, r]),
                                        float(stop.rival_separation_cm[node, heading, r])))
        rivals = tuple(rivals)
    return StopEvidence(uncertainty, float(stop.reference_overlap[node, heading]),
                        float(stop.source_overlap[node, heading]), refined, rivals)


def corrected_pose(estimate_world_from_cam: np.ndarray, reg: Registration) -> np.ndarray | None:
    """The pose the registration says the camera is at: ``estimate @ transform`` (None when failed)."""
    if reg.transform is None:
        return None
    return np.asarray(estimate_world_from_cam, np.float64) @ reg.transform


class StopRuleChecker:
    """The stop rule on one scene: the step's estimator, plus a refining one when the rule refines.

    ``estimator`` gives U_cu every step (and the rivals' checks); ``refiner``
    (same scene and intrinsics, ``rule.refine`` configuration) re-measures
    candidates. Extra renders and registrations run only for candidates.
    """

    def __init__(self, rule: StopRule, estimator: CameraUncertaintyEstimator,
                 refiner: CameraUncertaintyEstimator | None = None):
        if rule.refine is not None and (refiner is None or refiner.config != rule.refine):
            raise ValueError("StopRuleChecker: the rule refines candidates; pass an estimator with rule.refine")
        self.rule, self.estimator, self.refiner = rule, estimator, refiner

    @classmethod
    def for_scene(cls, scene_dir: Path | str, intr: Intrinsics, rule: StopRule,
                  icp: ICPConfig = DEFAULT_ICP) -> StopRuleChecker:
        refiner = CameraUncertaintyEstimator(scene_dir, intr, rule.refine) if rule.refine is not None else None
        return cls(rule, CameraUncertaintyEstimator(scene_dir, intr, icp), refiner)

    def primary(self, color: np.ndarray, depth: np.ndarray, estimate: np.ndarray | None) -> tuple[Registration,
                                                                                                 StopEvidence]:
        reg = self.estimator.register(color, depth, estimate)
        return reg, StopEvidence(reg.uncertainty(), reg.reference_overlap, reg.source_overlap)

    def extra(self, color: np.ndarray, depth: np.ndarray, estimate: np.ndarray, primary: Registration,
              alternatives: list[np.ndarray], refine: bool = True, rivals: bool = True,
              all_rivals: bool = True) -> tuple[CameraUncertainty | None, tuple[RivalEvidence, ...] | None]:
        """The refined U_cu and the rivals' checks of a candidate (each None when not asked for).

        ``all_rivals=False`` stops as soon as the verdict is known to be "no": after a refined U_cu outside
        the thresholds (rivals None), or at the first rival that refuses.
        """
        refined = None
        if refine and self.refiner is not None:
            refined = self.refiner(color, depth, estimate)
            if not all_rivals and not refined.confident(self.rule.cm, self.rule.deg):
                return refined, None  # refused already: the rivals cannot change the verdict
        found: list[RivalEvidence] | None = None
        here = corrected_pose(estimate, primary)
        if rivals and here is not None:
            found = []
            for alt in alternatives:
                reg = self.estimator.register(color, depth, alt)
                there = corrected_pose(alt, reg)
                sep = pose_error(here, there) if there is not None else (math.inf, math.inf)
                r = RivalEvidence(reg.uncertainty(), reg.reference_overlap, float(sep[0]), float(sep[1]))
                found.append(r)
                if not all_rivals and self.rule.refused_by(r):
                    break
        return refined, (tuple(found) if found is not None else None)

    def __call__(self, color: np.ndarray, depth: np.ndarray, estimate: np.ndarray | None,
                 alternatives: list[np.ndarray] = ()) -> StopDecision:
        """The verdict on ``estimate`` for the frame; ``alternatives``: the relocaliser's other hypotheses."""
        reg, e = self.primary(color, depth, estimate)
        if not (self.rule.candidate(e) and self.rule.needs_extra):
            return StopDecision(self.rule.fires(e), e, 0.0)
        t0 = time.perf_counter()
        refined, rivals = self.extra(color, depth, estimate, reg, list(alternatives),
                                     refine=self.rule.refine is not None, rivals=self.rule.check_rivals,
                                     all_rivals=False)
        e = dataclasses.replace(e, refined=refined, rivals=rivals)
        return StopDecision(self.rule.fires(e), e, 1e3 * (time.perf_counter() - t0))
