"""Weight-free metrics against values computed by hand on small inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cogrobot.config.evaluation import EvalConfig
from cogrobot.eval import metrics as M
from cogrobot.eval.evaluate import VideoEvaluator, evaluate, markdown_table, write_metrics
from cogrobot.eval.stats import summarize


def const_video(values, h=16, w=16):
    """(1, F, 3, h, w) with frame i filled with values[i]."""
    return torch.tensor(values, dtype=torch.float32).view(1, -1, 1, 1, 1).expand(1, len(values), 3, h, w).clone()


def test_psnr_of_known_mse_per_frame_averaged():
    target = const_video([0.0, 0.0, 0.0])
    pred = const_video([1.0, 0.1, 0.01])  # frame MSE 1, 1e-2, 1e-4 -> 0, 20, 40 dB
    assert M.psnr_per_clip(pred, target).item() == pytest.approx(20.0, abs=1e-4)
    assert M.psnr_per_clip(pred[:, 1:], target[:, 1:]).item() == pytest.approx(30.0, abs=1e-4)


def test_psnr_uint8_input_and_identical_frames_capped():
    target = torch.zeros(2, 2, 3, 16, 16, dtype=torch.uint8)
    pred = torch.full_like(target, 51)  # 51/255 = 0.2 -> MSE 0.04
    assert M.psnr_per_clip(pred, target).tolist() == pytest.approx([10 * math.log10(1 / 0.04)] * 2, abs=1e-4)
    assert M.psnr_per_clip(target, target).tolist() == [M.PSNR_CAP_DB, M.PSNR_CAP_DB]


def test_ssim_identical_is_one_and_constant_images_match_formula():
    x = torch.rand(2, 3, 3, 24, 24, generator=torch.Generator().manual_seed(0))
    assert M.ssim_per_clip(x, x).tolist() == pytest.approx([1.0, 1.0], abs=1e-6)
    # constant images: the structure/contrast term is C2/C2 = 1, luminance (2ab + C1) / (a^2 + b^2 + C1)
    a, b, c1 = 0.2, 0.4, 0.01**2
    want = (2 * a * b + c1) / (a * a + b * b + c1)
    got = M.ssim_per_clip(const_video([a], 24, 24), const_video([b], 24, 24)).item()
    assert got == pytest.approx(want, abs=1e-5)


def test_video_checks_reject_bad_input():
    with pytest.raises(ValueError, match=r"\(B, F, 3, H, W\)"):
        M.psnr_per_clip(torch.zeros(1, 3, 16, 16), torch.zeros(1, 3, 16, 16))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        M.psnr_per_clip(const_video([2.0]), const_video([0.0]))
    with pytest.raises(ValueError, match="differ in shape"):
        M.ssim_per_clip(const_video([0.0, 0.0]), const_video([0.0]))
    with pytest.raises(ValueError, match="11x11"):
        M.ssim_per_clip(const_video([0.0], 8, 8), const_video([0.0], 8, 8))


def test_epe_of_known_flows_and_zero_flow_baseline():
    gt = torch.zeros(2, 3, 4, 5, 2)
    gt[..., 0], gt[..., 1] = 3.0, 4.0
    assert M.zero_flow_epe_per_clip(gt).tolist() == pytest.approx([5.0, 5.0])
    pred = gt.clone()
    pred[0, :, :2] += torch.tensor([6.0, 8.0])  # 2 of 4 rows off by 10 px -> mean 5 in clip 0
    assert M.epe_per_clip(pred, gt).tolist() == pytest.approx([5.0, 0.0])
    assert M.epe_per_clip(pred.movedim(-1, 2), gt).tolist() == pytest.approx([5.0, 0.0])  # (B, F, 2, H, W)
    with pytest.raises(ValueError, match="in pixels"):
        M.epe_per_clip(torch.zeros(1, 2, 4, 4, 3), torch.zeros(1, 2, 4, 4, 3))


def test_frechet_distance_of_known_gaussians():
    # 1-D: (0 - 2)^2 + 1 + 4 - 2 * sqrt(1 * 4) = 5
    assert M.frechet_distance([0.0], [[1.0]], [2.0], [[4.0]]) == pytest.approx(5.0)
    # diagonal: |mu1 - mu2|^2 + sum (sqrt(a_i) - sqrt(b_i))^2
    a, b = np.array([1.0, 4.0, 9.0]), np.array([4.0, 1.0, 9.0])
    mu1, mu2 = np.array([1.0, 0.0, 0.0]), np.array([0.0, 2.0, 0.0])
    want = 1 + 4 + (1 - 2) ** 2 + (2 - 1) ** 2 + 0
    assert M.frechet_distance(mu1, np.diag(a), mu2, np.diag(b)) == pytest.approx(want)
    # a rotated full covariance against itself is 0
    q = np.linalg.qr(np.random.default_rng(0).normal(size=(4, 4)))[0]
    s = q @ np.diag([1.0, 2.0, 3.0, 4.0]) @ q.T
    assert M.frechet_distance(np.ones(4), s, np.ones(4), s) == pytest.approx(0.0, abs=1e-8)


def test_gaussian_stats_matches_numpy():
    x = np.array([[0.0, 1.0], [2.0, 1.0], [4.0, 4.0]])
    mu, cov = M.gaussian_stats(x)
    assert mu.tolist() == pytest.approx([2.0, 2.0])
    assert cov.ravel().tolist() == pytest.approx([4.0, 3.0, 3.0, 3.0])


def test_summarize_t_interval_by_hand():
    s = summarize([1.0, 2.0, 3.0])
    half = 4.302652729911275 / math.sqrt(3)  # t_{0.975, 2} from tables, std = 1
    assert (s["mean"], s["std"], s["n"]) == (2.0, 1.0, 3)
    assert (s["ci_low"], s["ci_high"]) == pytest.approx((2 - half, 2 + half))
    assert summarize([7.0]) == {"mean": 7.0, "std": None, "ci_low": None, "ci_high": None, "n": 1}
    with pytest.raises(ValueError, match="non-finite"):
        summarize([1.0, float("nan")])


def test_evaluate_skips_given_first_frame_by_default(tmp_path):
    target = const_video([0.5, 0.0, 0.0]).repeat(2, 1, 1, 1, 1)
    pred = const_video([0.0, 0.1, 0.1]).repeat(2, 1, 1, 1, 1)  # frame 0 would be 6.02 dB
    gt = torch.zeros(2, 2, 16, 16, 2)
    r = evaluate(pred, target, flow_pred=gt + torch.tensor([0.0, 2.0]), flow_gt=gt, ids=["a", "b"])
    m = r["metrics"]
    assert m["psnr"]["mean"] == pytest.approx(20.0, abs=1e-4) and m["psnr"]["std"] == pytest.approx(0.0, abs=1e-6)
    assert m["epe"]["mean"] == pytest.approx(2.0) and m["epe_zero_flow"]["mean"] == pytest.approx(0.0)
    assert [c["id"] for c in r["clips"]] == ["a", "b"] and r["clips"][0]["psnr"] == pytest.approx(20.0, abs=1e-4)
    # Still-frame baseline: frames 1..2 (0.0) against copies of frame 0 (0.5): MSE 0.25 -> 6.02 dB.
    assert m["psnr_still"]["mean"] == pytest.approx(10 * math.log10(4), abs=1e-4)
    static = const_video([0.3, 0.3, 0.3]).repeat(2, 1, 1, 1, 1)
    r = evaluate(pred, static)
    assert r["metrics"]["psnr_still"]["mean"] == pytest.approx(M.PSNR_CAP_DB)  # a still frame is exact here
    assert (
        r["metrics"]["psnr_gt_flow"]["available"] is False
        and "not a flow-guided run" in (r["metrics"]["psnr_gt_flow"]["reason"])
    )
    ev = VideoEvaluator()
    ev.update(pred, target, pred_from_gt_flow=target, reconstruction=pred)  # perfect clip from the GT flow
    assert ev.result()["metrics"]["psnr_gt_flow"]["mean"] == pytest.approx(M.PSNR_CAP_DB)
    assert ev.result()["metrics"]["psnr_autoencoder"]["mean"] == pytest.approx(20.0, abs=1e-4)  # = PSNR of pred
    assert r["metrics"]["ssim_still"]["mean"] == pytest.approx(1.0, abs=1e-3) and r["clips"][0]["ssim_still"]
    with_first = evaluate(pred, target, EvalConfig(score_first_frame=True))
    assert with_first["metrics"]["psnr"]["mean"] == pytest.approx((20 * math.log10(2) + 40) / 3, abs=1e-3)


def test_unavailable_metrics_are_notices_not_numbers(tmp_path):
    x = torch.rand(2, 3, 3, 16, 16)
    r = evaluate(x, x, EvalConfig(lpips_alexnet=str(tmp_path / "missing.safetensors")))
    for name in ("lpips", "fvd", "epe", "epe_zero_flow"):
        assert r["metrics"][name]["available"] is False and r["metrics"][name]["reason"]
        assert "mean" not in r["metrics"][name] and "value" not in r["metrics"][name]
    assert "missing.safetensors" in r["metrics"]["lpips"]["reason"]
    assert all(c["lpips"] is None for c in r["clips"])
    (tmp_path / "run").mkdir()
    path = write_metrics(r, tmp_path / "run" / "metrics.json", tmp_path / "run" / "metrics.md")
    md = (tmp_path / "run" / "metrics.md").read_text()
    # lpips, fvd, epe, epe_zero_flow and the paired EPE difference (no flow: nothing to pair)
    assert path.name == "metrics.json" and md.count("| unavailable |") == 5 and "t-interval" in md
    assert md.count("| n/a |") == 5  # the ground-truth-flow, autoencoder and compositing diagnostics do not apply
    assert markdown_table(r) == md


def test_frechet_eigen_method_matches_scipy_sqrtm():
    from scipy import linalg

    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(50, 6)), rng.normal(size=(40, 6)) * 2 + 1
    (m1, s1), (m2, s2) = M.gaussian_stats(a), M.gaussian_stats(b)
    want = ((m1 - m2) ** 2).sum() + np.trace(s1 + s2 - 2 * linalg.sqrtm(s1 @ s2).real)
    assert M.frechet_distance(m1, s1, m2, s2) == pytest.approx(want, rel=1e-8)


def test_paired_differences_and_generated_frames():
    """psnr_minus_still / epe_minus_zero_flow are per-clip differences with their own interval; the generator's
    frames before compositing are scored beside the composited ones."""
    g = torch.Generator().manual_seed(0)
    target = torch.rand(3, 4, 3, 16, 16, generator=g)
    pred = (target + 0.05 * torch.randn(target.shape, generator=g)).clamp(0, 1)
    raw = (target + 0.2 * torch.randn(target.shape, generator=g)).clamp(0, 1)
    flow_gt = torch.randn(3, 3, 16, 16, 2, generator=g)
    flow_pred = flow_gt + 0.1 * torch.randn(flow_gt.shape, generator=g)
    ev = VideoEvaluator()
    ev.update(pred, target, flow_pred, flow_gt, generated=raw, flow_generated=flow_gt + 0.5)
    r = ev.result()
    m, clips = r["metrics"], r["clips"]
    want = [c["psnr"] - c["psnr_still"] for c in clips]
    assert m["psnr_minus_still"]["mean"] == pytest.approx(sum(want) / 3, abs=1e-4)
    assert m["psnr_minus_still"]["n"] == 3 and m["psnr_minus_still"]["ci_low"] < m["psnr_minus_still"]["mean"]
    assert m["epe_minus_zero_flow"]["mean"] < 0  # a near-perfect flow beats predicting none
    assert m["epe_minus_zero_flow"]["mean"] == pytest.approx(m["epe"]["mean"] - m["epe_zero_flow"]["mean"], abs=1e-5)
    assert m["psnr_generated"]["mean"] < m["psnr"]["mean"]  # the noisier raw frames score lower
    assert m["epe_generated"]["mean"] == pytest.approx(0.5 * 2**0.5, abs=1e-5)  # off by (0.5, 0.5) everywhere


def test_one_plain_sentence_per_baseline():
    """Issue 16 item 14: whether the model beats each baseline, from the paired intervals (their own entry in
    metrics.json, else the per-clip values); 'does not beat' and 'ties' when the interval says so."""
    from cogrobot.eval.evaluate import baseline_sentences, paired, verdict

    claim = verdict("Flow-guided video", "copying the first frame", summarize([0.1, 0.16, 0.22]), "dB", "higher")
    lo, hi = summarize([0.1, 0.16, 0.22])["ci_low"], summarize([0.1, 0.16, 0.22])["ci_high"]
    assert (
        claim
        == f"Flow-guided video beats copying the first frame by 0.16 dB (paired 95% interval {lo:.2f} to {hi:.2f})."
    )
    worse = verdict("V", "B", {"mean": -1.2, "ci_low": -1.6, "ci_high": -0.8}, "dB", "higher")
    assert worse == "V does not beat B: 1.20 dB worse (paired 95% interval 0.80 to 1.60)."
    tie = verdict("V", "B", {"mean": 0.05, "ci_low": -0.1, "ci_high": 0.2}, "dB", "higher")
    assert tie == "V ties with B: 0.05 dB better, but the paired 95% interval (-0.10 to 0.20) includes zero."
    flow = verdict("F", "predicting no motion", {"mean": -0.12, "ci_low": -0.19, "ci_high": -0.05}, "px", "lower")
    assert flow == "F beats predicting no motion by 0.12 px of end-point error (paired 95% interval 0.05 to 0.19)."
    one = verdict("V", "B", {"mean": 0.3, "ci_low": None, "ci_high": None, "n": 1}, "dB", "higher")
    assert "on its one clip" in one and "does not show that it beats it" in one

    g = torch.Generator().manual_seed(0)
    target = torch.rand(3, 4, 3, 16, 16, generator=g)
    noisy = lambda s: (target + s * torch.randn(target.shape, generator=g)).clamp(0, 1)  # noqa: E731
    flow_gt = torch.randn(3, 3, 16, 16, 2, generator=g)
    ev = VideoEvaluator()
    ev.update(
        noisy(0.1),
        target,
        flow_gt * 0.5,
        flow_gt,
        ["a", "b", "c"],
        pred_from_gt_flow=noisy(0.05),
        reconstruction=noisy(0.01),
    )
    r = ev.result()
    sentences = baseline_sentences(r)
    assert [s.split(" ")[0] for s in sentences] == ["Flow-guided", "Text-to-flow's", "Flow-guided", "Flow-guided"]
    assert "copying the first frame" in sentences[0] and "predicting no motion" in sentences[1]
    assert sentences[2].startswith("Flow-guided video does not beat the autoencoder's reconstruction")  # its ceiling
    assert sentences[3].startswith("Flow-guided video does not beat the same model given the ground-truth flow")
    assert paired(r, "psnr", "psnr_still") is r["metrics"]["psnr_minus_still"]  # metrics.json's own interval
    by_clip = [c["psnr"] - c["psnr_autoencoder"] for c in r["clips"]]
    assert paired(r, "psnr", "psnr_autoencoder") == summarize(by_clip)
    assert "\n- Flow-guided video" in markdown_table(r)
    # 1 dB and 0.05 SSIM below on every clip, listed in another order; SFT's LPIPS (none here) is left out
    sft = {**r, "clips": [{**c, "psnr": c["psnr"] - 1.0, "ssim": c["ssim"] - 0.05} for c in reversed(r["clips"])]}
    against, ssim = baseline_sentences(r, sft)[4:]
    assert against.startswith("Flow-guided video beats SFT video (the same generator without flow) by 1.00 dB")
    assert ssim.startswith("Flow-guided video beats SFT video (the same generator without flow) by 0.050 SSIM")
    assert "(paired 95% interval 0.050 to 0.050)" in ssim, ssim


def test_flow_against_sft_over_training_seeds():
    """Several training seeds scored on one set of clips: per clip, flow - SFT averaged over the seeds, then the
    interval over the clips (the clip the unit, as for one seed); clips scored by one seed only give none."""
    from cogrobot.eval.evaluate import paired_over_seeds
    from cogrobot.experiment.ablate import over_seeds

    def result(values: dict, ids=("a", "b", "c", "d")):
        clips = [{"id": i, "psnr": v} for i, v in zip(ids, values)]
        return {"clips": clips, "metrics": {"psnr": {"available": True, "unit": "dB", "better": "higher"}}}

    sft = [result([20.0, 21.0, 22.0, 23.0]), result([20.5, 21.5, 22.5, 23.5])]
    flow = [
        result([21.0, 21.5, 23.0, 23.8]),
        result([21.1, 22.3, 23.1, 24.5]),
    ]  # seed diffs 1, .5, 1, .8 / .6, .8, .6, 1
    pairs = list(zip(flow, sft))
    diff = paired_over_seeds(pairs, "psnr")
    want = summarize([0.8, 0.65, 0.8, 0.9])  # per clip, the mean over the two seeds
    assert {k: pytest.approx(v) for k, v in want.items()} == diff
    (line,) = over_seeds(pairs)
    assert (
        line.startswith("2 seeds, per clip averaged over them: Flow-guided video beats SFT video") and "0.79 dB" in line
    )
    other = result([21.0, 21.5, 23.0, 23.8], ids=("a", "b", "c", "e"))  # a seed scored on other clips
    assert paired_over_seeds([pairs[0], (other, result([20.0] * 4, ids=("a", "b", "c", "e")))], "psnr") is None
    assert paired_over_seeds([(result([21.0, None, 23.0, 23.8]), sft[0])], "psnr") is None  # a clip lacks a value
