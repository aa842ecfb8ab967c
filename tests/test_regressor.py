"""The scene-coordinate regressor (policy/regressor/) on a tiny fixture scene, with a tiny encoder.

The scene is the oracle fixture (a 6 x 3 m box room with a pillar, its pose
lattice and uncertainty files: ``policy.fixtures.oracle_scene``), recoloured
so that a surface's colour is a smooth function of its position, with a basis
stream rendered into it at 160 x 120: the environment, the eval method and the
head cache all run on one folder in seconds. An untrained tiny encoder then
passes enough of the colour on for a head to learn the coordinates; learning
features for real scenes is the pretraining's job (its test only checks the
run's mechanics). Random texture would need a trained encoder.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from aclkit import fileio
from aclkit.conventions import PlanarPose, pose_error, world_from_cam_planar
from aclkit.fileio import FormatError
from aclkit.scene_format import Frame, SceneLayout, frame_name, read_stream, write_frame
from policy.regressor import coordinates as C
from policy.regressor.network import Encoder, Head, load_encoder, load_head, robust_3d_loss, save_encoder
from policy.regressor.settings import (EncoderConfig, HeadConfig, HeadFitConfig, InputMode, LocaliserConfig,
                                       LossConfig, PretrainConfig, PretrainData, RobustLoss, from_mapping)
from policy.relocaliser.ransac import RansacConfig

TINY = EncoderConfig(input_mode=InputMode.RGB, widths=(8, 8, 16, 16), res_blocks=1, neck=32, feature_dim=32,
                     image_height=120)
FIT = HeadFitConfig(head=HeadConfig(hidden=(64, 64)), loss=LossConfig(tau_start_m=0.5, tau_end_m=0.02),
                    buffer_size=20000, passes=1, steps=1000, batch_size=1024, lr=1e-2, threads=1, seed=0)
LOC = LocaliserConfig(threads=1, ransac=RansacConfig(check_colour=False, batch_size=64, first_cull=16,
                                                     max_hypotheses=128, max_generation_attempts=2000))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The oracle scene with a 160 x 120 basis stream: 3 x 2 positions, 8 headings."""
    from policy.fixtures.oracle_scene import INTR, build_oracle_scene
    from policy.scene.renderer import MitsubaRenderer

    root = build_oracle_scene(tmp_path_factory.mktemp("scr") / "oracle-test-00", test_starts=2)
    layout = SceneLayout(root)
    verts, tris, _ = fileio.read_mesh_ply(layout.mesh)
    unit = verts / np.array([6.0, 3.0, 2.5])  # colour from position: red along x, green along y, blue up
    fileio.write_mesh_ply(layout.mesh, verts, tris, np.clip(40 + 180 * unit, 0, 255).astype(np.uint8))
    stream = layout.stream(fileio.read_json(layout.scan_plan)["stream"])
    renderer = MitsubaRenderer(layout.mesh, INTR)
    i = 0
    for x in (1.0, 2.0, 3.2):
        for y in (1.0, 2.0):
            for k in range(8):
                pose = world_from_cam_planar(PlanarPose(x, y, 2 * math.pi * k / 8))
                f = renderer.render(pose)
                write_frame(stream, Frame(frame_name(i), f.color, f.depth, pose))
                i += 1
    return root


@pytest.fixture(scope="module")
def encoder_file(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("enc") / "regressor-encoder-tiny.pt"
    save_encoder(path, Encoder(TINY), {"note": "random weights, a test fixture"})
    return path


@pytest.fixture(scope="module")
def fitted(scene, encoder_file):
    from policy.regressor.head_fitting import fit_head

    encoder, _ = load_encoder(encoder_file)
    intr, frames = read_stream(SceneLayout(scene).stream("seq-50cm-60deg"))
    head, report = fit_head(encoder, frames, intr, FIT)
    return encoder, head, report, intr, frames


# ------------------------------------------------------------------ shapes and settings


def test_shapes_and_the_cell_to_pixel_mapping():
    enc = Encoder(dataclasses.replace(TINY, input_mode=InputMode.GRAY))
    x = torch.zeros(2, 1, 64, 80)
    f = enc(x)
    assert f.shape == (2, 32, 8, 10)
    head = Head(32, HeadConfig(hidden=(16,)))
    head.centre.copy_(torch.tensor([1.0, 2.0, 3.0]))
    out = head(f)
    assert out.shape == (2, 3, 8, 10)
    assert torch.allclose(out[0, :, 0, 0], torch.tensor([1.0, 2.0, 3.0]))  # a fresh head answers its centre
    with pytest.raises(ValueError, match="multiples of 8"):
        enc(torch.zeros(1, 1, 60, 80))
    with pytest.raises(ValueError, match=r"\(B, 1, H, W\)"):
        enc(torch.zeros(1, 3, 64, 80))
    assert C.working_size(640, 480, 240) == (320, 240)
    assert C.working_size(160, 120, 120, 1.25) == (200, 152)
    grid = C.cell_grid(640, 480, (320, 240))
    assert grid.shape == (30, 40)
    # Cell (i, j) is working pixel (8i + 4, 8j + 4), centre 8j + 4.5 -> original column floor(2 (8j + 4.5)).
    assert grid.u[0, 0] == 9 and grid.v[0, 0] == 9 and grid.u[0, 39] == 633
    img = C.encoder_input(np.full((120, 160, 3), 7, np.uint8), InputMode.RGB, (80, 64))
    assert img.shape == (3, 64, 80) and torch.isfinite(img).all()


def test_the_robust_loss_is_linear_below_tau_and_soft_above():
    pred = torch.tensor([[0.0, 0.0, 0.05], [0.0, 0.0, 4.0]])
    true = torch.zeros(2, 3)
    soft = robust_3d_loss(pred, true, 1.0, RobustLoss.SOFT_CLAMP)
    assert soft.item() == pytest.approx((0.05 + 2.0) / 2)  # sqrt(1 * 4) for the outlier
    assert robust_3d_loss(pred, true, 1.0, RobustLoss.EUCLIDEAN).item() == pytest.approx((0.05 + 4.0) / 2)


def test_settings_reject_unknown_keys_bad_options_and_ranges(tmp_path):
    with pytest.raises(FormatError, match=r"x\.yaml.*unknown key.*'stepz'"):
        from_mapping(PretrainConfig, {"stepz": 3}, "x.yaml")
    with pytest.raises(FormatError, match=r"encoder\.input_mode.*'grey'"):
        from_mapping(PretrainConfig, {"encoder": {"input_mode": "grey"}}, "x.yaml")
    with pytest.raises(FormatError, match="image_height"):
        from_mapping(PretrainConfig, {"encoder": {"image_height": 100}}, "x.yaml")
    with pytest.raises(ValueError, match="LossConfig.kind"):
        LossConfig(kind="huber")
    cfg = from_mapping(PretrainConfig, {"encoder": {"input_mode": "rgb"}, "loss": {"kind": "euclidean"}}, "x.yaml")
    assert cfg.encoder.input_mode is InputMode.RGB and cfg.encoder.in_channels == 3
    assert cfg.loss.kind is RobustLoss.EUCLIDEAN
    from policy.regressor.encoder_training import CONFIG_DIR, load_pretrain_config

    shipped = load_pretrain_config(CONFIG_DIR / "encoder.yaml")
    assert shipped.data.max_scenes == 3 and shipped.encoder.feature_dim == 512
    assert FIT.key("a" * 64) != FIT.key("b" * 64) != dataclasses.replace(FIT, steps=401).key("b" * 64)


# ------------------------------------------------------------------ fitting and localising


def test_head_fitting_reduces_the_error_and_localises_a_basis_frame(fitted):
    from policy.regressor.localiser import RegressorLocaliser

    encoder, head, report, intr, frames = fitted
    assert report.buffer > 1000 and report.frames == len(frames) and report.frames_skipped == 0
    assert report.median_error_end_m < 0.5 * report.median_error_start_m
    assert report.curve[-1][1] < report.curve[0][1]
    loc = RegressorLocaliser(encoder, head, LOC)
    errors = []
    for f in frames[::7]:
        hyps = loc.localise(f.color, f.depth, intr, np.random.default_rng(0))
        assert 1 <= len(hyps) <= 4
        errors.append(pose_error(hyps[0].world_from_cam, f.world_from_cam))
    good = [d < 5 and cm < 5 for d, cm in errors]
    assert sum(good) >= 2, errors  # (7 frames; colour only roughly encodes position under the renderer's shading)
    assert np.median([cm for _, cm in errors]) < 15, errors
    # No estimate without enough valid depth.
    f = frames[0]
    assert loc.localise(f.color, np.zeros_like(f.depth), intr, np.random.default_rng(0)) == []


def test_fitting_and_localising_repeat_under_a_seed(fitted):
    from policy.regressor.head_fitting import fit_head
    from policy.regressor.localiser import RegressorLocaliser

    encoder, head, report, intr, frames = fitted
    short = dataclasses.replace(FIT, steps=100)
    one, _ = fit_head(encoder, frames, intr, short)
    again, _ = fit_head(encoder, frames, intr, short)
    for (k, a), b in zip(one.state_dict().items(), again.state_dict().values()):
        assert torch.equal(a, b), k
    other, _ = fit_head(encoder, frames, intr, dataclasses.replace(short, seed=1))
    assert not torch.equal(other.mlp[0].weight, one.mlp[0].weight)
    loc = RegressorLocaliser(encoder, head, LOC)
    f = frames[3]
    a = loc.localise(f.color, f.depth, intr, np.random.default_rng(5))
    b = loc.localise(f.color, f.depth, intr, np.random.default_rng(5))
    assert [h.world_from_cam.tolist() for h in a] == [h.world_from_cam.tolist() for h in b]


# ------------------------------------------------------------------ the cache and bad input


def test_the_head_cache_is_reused_and_invalidated(scene, encoder_file):
    from policy.regressor.localiser import HEAD_FOLDER, cached_head, head_path, shared_encoder

    encoder, sha = shared_encoder(encoder_file)
    fit = dataclasses.replace(FIT, steps=30)
    head, meta, fitted_now = cached_head(scene, encoder, sha, fit)
    path = head_path(scene, fit, sha)
    assert fitted_now and path.is_file() and path.parent.name == HEAD_FOLDER
    assert meta["stream"] == "seq-50cm-60deg" and meta["encoder_sha256"] == sha
    stamp = path.stat().st_mtime_ns
    again, _, fitted_again = cached_head(scene, encoder, sha, fit)
    assert not fitted_again and path.stat().st_mtime_ns == stamp
    assert torch.equal(again.mlp[0].weight, head.mlp[0].weight)
    # Other settings: another file, fitted anew; the first stays.
    changed = dataclasses.replace(fit, steps=31)
    _, _, refit = cached_head(scene, encoder, sha, changed)
    assert refit and head_path(scene, changed, sha) != path and path.is_file()
    # Another encoder: another key.
    _, _, refit_enc = cached_head(scene, encoder, "0" * 64, fit)
    assert refit_enc
    # A damaged cache file is refitted, not trusted.
    path.write_bytes(b"not a head")
    _, _, refit_bad = cached_head(scene, encoder, sha, fit)
    assert refit_bad and load_head(path)[1]["key"] == fit.key(sha)
    # The cache is hidden: the scene folder's manifest rules (which list every other file) are untouched.
    assert not any(fileio.TEMPORARY_FILE_RE.match(p.name) for p in path.parent.iterdir())


def _fit_in_a_process(scene: str, encoder_file: str, steps: int) -> bool:
    from policy.regressor.localiser import cached_head, shared_encoder

    encoder, sha = shared_encoder(encoder_file)
    return cached_head(scene, encoder, sha, dataclasses.replace(FIT, steps=steps))[2]


def test_workers_reaching_a_scene_together_fit_its_head_once(scene, encoder_file):
    """Two processes ask for the same uncached head at once (two evaluation workers): one fits it, the other
    waits on the cache's lock and reads that file."""
    import concurrent.futures as cf
    import multiprocessing

    with cf.ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        fitted = list(pool.map(_fit_in_a_process, [str(scene)] * 2, [str(encoder_file)] * 2, [33] * 2))
    assert sorted(fitted) == [False, True]


def test_bad_input_names_the_file_and_field(scene, encoder_file, tmp_path, fitted):
    from policy.regressor.localiser import RegressorLocaliser, cached_head, shared_encoder

    junk = tmp_path / "junk.pt"
    torch.save({"format": "something-else"}, junk)
    with pytest.raises(FormatError, match=r"junk\.pt.*'format'"):
        load_encoder(junk)
    with pytest.raises(FormatError, match=r"missing\.pt.*not found"):
        load_encoder(tmp_path / "missing.pt")
    record = torch.load(encoder_file, weights_only=True)
    record["config"]["widths"] = [8, 8, 16, 99]
    bad = tmp_path / "bad.pt"
    torch.save(record, bad)
    with pytest.raises(FormatError, match=r"bad\.pt.*'state_dict'"):
        load_encoder(bad)
    record["config"]["input_mode"] = "grey"
    torch.save(record, bad)
    with pytest.raises(FormatError, match=r"bad\.pt.*config\.input_mode"):
        load_encoder(bad)
    # A scene whose basis stream has no frames.
    from policy.fixtures.oracle_scene import build_oracle_scene

    empty = build_oracle_scene(tmp_path / "oracle-empty", test_starts=1)
    encoder, sha = shared_encoder(encoder_file)
    with pytest.raises(FormatError, match=r"seq-50cm-60deg.*no frames"):
        cached_head(empty, encoder, sha, FIT)
    (empty / "basis" / "scan.json").write_text("{}")
    with pytest.raises(FormatError, match=r"scan\.json.*'stream'"):
        cached_head(empty, encoder, sha, FIT)
    encoder, head, _, intr, frames = fitted
    loc = RegressorLocaliser(encoder, head, LOC)
    with pytest.raises(ValueError, match="depth is"):
        loc.localise(frames[0].color, frames[0].depth[:-8], intr, np.random.default_rng(0))
    with pytest.raises(ValueError, match="head reads 64 features"):
        RegressorLocaliser(encoder, Head(64, HeadConfig()), LOC)


# ------------------------------------------------------------------ pretraining


def test_pretraining_runs_resumes_and_exports(scene, tmp_path):
    from aclkit.scene_format import partial_folder
    from policy.regressor.encoder_training import pretrain

    # A dataset whose one train scene is still being built (its partial folder, render stage finished).
    data = tmp_path / "data"
    (data / "scenes").mkdir(parents=True)
    fileio.write_yaml(data / "splits.yaml", {"train": ["t-00", "t-01"], "test": []})
    import shutil

    part = partial_folder(data / "scenes" / "t-00")
    shutil.copytree(scene, part)
    fileio.write_json(part / "build.json", {"stages": {"scene": {}, "scan": {}, "render": {}}})
    config = PretrainConfig(name="tiny", data=PretrainData(dataset=str(data), split="train"), encoder=TINY,
                            head=HeadConfig(hidden=(16,)), steps=4, batch_size=2, crop_width=64, crop_height=48,
                            checkpoint_every=2, threads=1, seed=0)
    whole = pretrain(config, tmp_path / "run-a", tmp_path / "art-a", progress=False)
    assert whole is not None and whole.name == "regressor-encoder-tiny.pt"
    enc_a, prov = load_encoder(whole)
    assert prov["scenes"] == ["t-00"] and prov["steps"] == 4
    curve = (tmp_path / "art-a" / "regressor-encoder-tiny-curve.csv").read_text().splitlines()
    assert curve[0].startswith("step,loss") and len(curve) == 3
    assert (tmp_path / "art-a" / "regressor-encoder-tiny.yaml").is_file()
    # Interrupted after 2 steps, then resumed: the same encoder as the uninterrupted run.
    assert pretrain(config, tmp_path / "run-b", tmp_path / "art-b", progress=False, max_new_steps=2) is None
    assert not (tmp_path / "art-b").exists()
    resumed = pretrain(config, tmp_path / "run-b", tmp_path / "art-b", progress=False)
    enc_b, _ = load_encoder(resumed)
    for (k, a), b in zip(enc_a.state_dict().items(), enc_b.state_dict().values()):
        assert torch.equal(a, b), k
    # A run stopped early can be exported from its checkpoint, saying so.
    from policy.regressor.encoder_training import export_checkpoint

    stopped = dataclasses.replace(config, name="stopped")
    assert pretrain(stopped, tmp_path / "run-c", tmp_path / "art-c", progress=False, max_new_steps=2) is None
    _, prov_c = load_encoder(export_checkpoint(stopped, tmp_path / "run-c", tmp_path / "art-c"))
    assert prov_c["steps"] == 2 and prov_c["steps_planned"] == 4
    with pytest.raises(FormatError, match="another configuration"):
        pretrain(dataclasses.replace(config, steps=6), tmp_path / "run-b", tmp_path / "art-b", progress=False)


# ------------------------------------------------------------------ the eval method


def test_the_eval_method_runs_an_episode(scene, encoder_file):
    from eval import methods as M
    from eval.baselines import NoMovementSCR, NoMovementSCRConfig
    from eval.protocol import EvalConfig, env_config, run_episode
    from aclkit.uncertainty_format import read_test_starts
    from policy.agent.env import ActiveLocalizationEnv

    assert "no-movement-scr" in M.expand("all") and M.BASELINES.index("no-movement-scr") == 1
    assert M.spec("no-movement-scr").label == "No-movement (SCR)" == M.LABELS["no-movement-scr"]
    assert M.PAPER_FINE["no-movement-scr"] == (14.90, 0.0)
    config = EvalConfig(mode="cached", workers=1, max_steps=5)
    env = ActiveLocalizationEnv([str(scene)], config=env_config(config, "no-movement"))
    policy = NoMovementSCR(NoMovementSCRConfig(encoder=str(encoder_file), fit=FIT, localiser=LOC))
    assert policy.config.encoder_sha256 == fileio.sha256_file(encoder_file)
    start = read_test_starts(scene)[0]
    ep = run_episode(env, policy, scene.name, 0, start, 0, config.thresholds)
    assert ep.n_steps == 0 and ep.end_reason == "policy-stop"
    answer = ep.steps[-1]
    truth = world_from_cam_planar(start)
    assert policy._estimate is not None and ep.extra["scr_hypotheses"] >= 1
    deg, cm = pose_error(policy._estimate, truth)
    assert answer.error_cm == pytest.approx(cm) and answer.error_deg == pytest.approx(deg)
    assert cm < 50, (deg, cm)  # the regressor's own estimate, not the lattice's (30 cm / 10 deg off there)
    assert answer.success == (cm < 5 and deg < 5)
    # The head was fitted once and cached in the scene folder under these settings' key.
    assert (scene / ".regressor" / f"head-{FIT.key(policy.config.encoder_sha256)}.pt").is_file()


def test_the_report_sets_the_scr_row_beside_the_papers_dsac_row():
    from eval.report_findings import gap_lines
    from eval.report_tables import paper_cells
    from eval import methods as M

    def row(method, acc):
        return {"method": method, "stream": "dense", "accuracy": acc, "coarse_accuracy": acc, "episodes": 20,
                "outcomes": {"stopped_wrong": 0, "success": int(acc)}}

    lines = gap_lines({"overall": [row("no-movement-scr", 20.0), row("scene-descent", 15.0)]})
    assert any(line.startswith("No-movement (SCR): 20.00% at 5 cm / 5° (paper 14.90%") for line in lines), lines
    assert any("NOT all above No-movement (SCR) (15.00% lowest vs 20.00%)" in line for line in lines), lines
    assert paper_cells(M.PAPER_FINE, "no-movement-scr")[0] != ""
