"""The four generator trainings and ``cogrobot predict`` on a tiny prepared dataset (dit-small tiny, 5 x 16 x 16)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from PIL import Image
from safetensors.torch import load_file

from cogrobot.assembler import Assembler
from cogrobot.cli import main
from cogrobot.config import BARE_CONFIG as BARE
from cogrobot.config import load_config
from cogrobot.core.errors import ConfigError
from cogrobot.data.store import load_normalizer, open_split
from cogrobot.registry import get_registry
from cogrobot.rundir import RunDir


def losses(folder) -> list[float]:
    return [json.loads(ln)["loss"] for ln in (folder / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def run(tmp_path_factory, tiny, tiny_data):
    """A run with all four tasks trained for 2 steps."""
    run_dir = tmp_path_factory.mktemp("run")
    for task in ("autoencoder", "text-to-flow", "flow-to-video", "sft"):
        tiny.train(task, tiny.video_config(), run_dir, tiny_data)
    return run_dir


def test_every_task_trains_into_its_folder(run):
    for task in ("autoencoder", "text-to-flow", "flow-to-video", "sft"):
        folder = run / "train" / task
        assert [json.loads(ln)["step"] for ln in (folder / "log.jsonl").read_text().splitlines()] == [1, 2]
        assert (folder / "model" / "model.safetensors").is_file() and (folder / "data.json").is_file()
    ae = load_file(str(RunDir(run).autoencoder_weights))
    assert int(ae["latent_std_steps"]) == 2  # the autoencoder really trained (its latent scale was updated)
    for task in ("text-to-flow", "flow-to-video", "sft"):  # ... and is frozen inside each generator
        gen = load_file(str(run / "train" / task / "model" / "model.safetensors"))
        assert all(torch.equal(gen[f"autoencoder.{k}"], v) for k, v in ae.items())
        desc = json.loads((run / "train" / task / "model" / "config.json").read_text())
        assert desc["init"]["conditioner"]["type"] == ("concat" if task == "flow-to-video" else "none")
        assert desc["config"]["autoencoder_path"] is None  # self-contained: no path into the run directory


@pytest.mark.parametrize("conditioner", ["concat", "cross-attention"])
def test_flow_to_video_trains_with_each_flow_conditioner(tmp_path, tiny, tiny_data, run, conditioner):
    _copy_autoencoder(run, tmp_path)
    summary = tiny.train(
        "flow-to-video", tiny.video_config("train.steps=1", conditioner=conditioner), tmp_path, tiny_data
    )
    assert summary["steps"] == 1 and np.isfinite(summary["final_loss"])


def _copy_autoencoder(run, run_dir) -> None:
    target = RunDir(run_dir).autoencoder_weights
    target.parent.mkdir(parents=True)
    target.write_bytes(RunDir(run).autoencoder_weights.read_bytes())


def test_errors_name_the_fix(tmp_path, tiny, tiny_data, run):
    with pytest.raises(ConfigError, match="run 'cogrobot train autoencoder'"):
        tiny.train("text-to-flow", tiny.video_config(), tmp_path, tiny_data)
    with pytest.raises(ConfigError, match="flow-to-video needs a flow conditioner"):
        tiny.train("flow-to-video", tiny.video_config(conditioner="none"), tmp_path, tiny_data)
    _copy_autoencoder(run, tmp_path)
    with pytest.raises(ConfigError, match=r"clips are \(5, 3, 16, 16\).*generator.frames/height/width"):
        tiny.train("sft", tiny.video_config("generator.height=32", "generator.width=32"), tmp_path, tiny_data)


def test_generator_resume_repeats_the_losses(tmp_path, tiny, tiny_data, run):
    for d in ("a", "b"):
        _copy_autoencoder(run, tmp_path / d)
    tiny.train("text-to-flow", tiny.video_config("train.steps=4"), tmp_path / "a", tiny_data)
    tiny.train("text-to-flow", tiny.video_config("train.steps=2"), tmp_path / "b", tiny_data)
    with pytest.raises(ConfigError, match="pass --resume"):
        tiny.train("text-to-flow", tiny.video_config("train.steps=4"), tmp_path / "b", tiny_data)
    with pytest.raises(ConfigError, match="same global batch"):
        config = tiny.video_config("train.steps=4", "train.batch_size=2")
        tiny.train("text-to-flow", config, tmp_path / "b", tiny_data, resume=True)
    tiny.train("text-to-flow", tiny.video_config("train.steps=4"), tmp_path / "b", tiny_data, resume=True)
    a, b = losses(tmp_path / "a" / "train" / "text-to-flow"), losses(tmp_path / "b" / "train" / "text-to-flow")
    assert len(a) == 4 and a == b


def test_init_from_loads_the_first_stage(tmp_path, tiny, tiny_data, run):
    _copy_autoencoder(run, tmp_path)
    msgs = []
    tiny.train(
        "sft",
        tiny.video_config("train.steps=1", "train.lr=1e-12", "train.ema_decay=0"),
        tmp_path,
        tiny_data,
        init_from=run / "train" / "sft",
        log=msgs.append,
    )
    assert any("initialised from" in m for m in msgs)
    a = load_file(str(run / "train" / "sft" / "checkpoints" / "step-00000002" / "ema.safetensors"))
    b = load_file(str(tmp_path / "train" / "sft" / "model" / "model.safetensors"))
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)


def test_predict_writes_flow_decoded_flow_and_clip(tmp_path, tiny_data, run):
    frame = tmp_path / "frame.png"
    Image.fromarray(np.array(open_split(tiny_data, "val")["first_frame"][0])).save(frame)
    out = tmp_path / "pred"
    res = CliRunner().invoke(
        main,
        ["predict", "--run", str(run), "--frame", str(frame), "--text", "task 0", "--out", str(out), "--steps", "2"],
    )
    assert res.exit_code == 0, res.output
    record = json.loads((out / "prediction.json").read_text())
    assert record["video_model"] == "flow-to-video" and record["text_to_flow"]
    flow = np.load(out / "flow.npy")
    assert flow.shape == (4, 16, 16, 2) and flow.dtype == np.float32
    flow_video = np.asarray(Image.open(out / "flow_video.png")).reshape(16, 5, 16, 3).transpose(1, 0, 2, 3)
    np.testing.assert_allclose(flow, load_normalizer(tiny_data).decode(flow_video), atol=1e-4)
    clip = Image.open(out / "clip.gif")
    assert clip.n_frames == 5 and clip.size == (16, 16)
    assert np.asarray(Image.open(out / "clip.png")).shape == (16, 80, 3)
    bad = CliRunner().invoke(
        main, ["predict", "--run", str(tmp_path), "--frame", str(frame), "--text", "x", "--out", str(out)]
    )
    assert bad.exit_code == 2 and "no trained models" in bad.output


def test_train_cli_runs_one_task(tmp_path, tiny, tiny_data, run):
    _copy_autoencoder(run, tmp_path)
    args = ["train", "sft", "--config", str(BARE), "--data", str(tiny_data), "--run-dir", str(tmp_path)]
    args += [*tiny.video_args(), "--steps", "1"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    assert json.loads(res.output[res.output.index("{") :])["steps"] == 1
    assert load_config(BARE).train.steps == 2000  # --steps changed this run only


@pytest.mark.parametrize("task", ["text-to-flow", "flow-to-video"])
def test_cached_latents_train_the_same_as_encoding_every_batch(tmp_path, tiny, run, tiny_data, task):
    """Pre-encoded latents (shared beside the autoencoder) give the losses of per-batch encoding."""
    import shutil

    from cogrobot.train.latents import describe

    curves = {}
    for cached in (False, True):
        run_dir = tmp_path / f"cached-{cached}"
        (run_dir / "train").mkdir(parents=True)
        shutil.copytree(
            run / "train" / "autoencoder", run_dir / "train" / "autoencoder", ignore=shutil.ignore_patterns("latents")
        )
        tiny.train(task, tiny.video_config(f"train.cache_latents={str(cached).lower()}"), run_dir, tiny_data)
        curves[cached] = losses(run_dir / "train" / task)
    assert curves[True] == pytest.approx(curves[False], rel=1e-4)
    folders = list(RunDir(run_dir).latent_cache.iterdir())
    assert len(folders) == 1 and folders[0].parent.parent == run_dir / "train" / "autoencoder"
    meta = describe(folders[0])
    assert meta["clips"] == len(open_split(tiny_data, "train")["start"]) and "first_frame" in meta["kinds"]
    assert not list(RunDir(tmp_path / "cached-False").latent_cache.glob("*"))  # off means off


def test_latent_cache_is_reused_and_keyed_by_the_autoencoder(tmp_path, tiny, run, tiny_data):
    from cogrobot.data.dataset import PreparedDataset
    from cogrobot.train.latents import cache_key, cached_latents
    from cogrobot.train.tasks import task_generator

    gen = task_generator("text-to-flow", Assembler(tiny.video_config(), get_registry()), RunDir(run))
    clips = PreparedDataset(tiny_data, "train")
    logs = []
    first = cached_latents(
        gen, clips, ("first_frame", "flow_video"), cache_root=tmp_path, content_hash="h", log=logs.append
    )
    again = cached_latents(gen, clips, ("flow_video",), cache_root=tmp_path, content_hash="h", log=logs.append)
    assert logs[-1].startswith("latents reused") and torch.equal(first["flow_video"], again["flow_video"])
    with torch.no_grad():
        direct = gen.encode(torch.stack([clips[i]["flow_video"] for i in range(2)]))
    torch.testing.assert_close(first["flow_video"][:2], direct, rtol=1e-4, atol=1e-5)
    key = cache_key(gen, "h", "train")
    with torch.no_grad():
        next(gen.autoencoder.parameters()).add_(0.01)
    assert cache_key(gen, "h", "train") != key  # new autoencoder weights never meet old latents
    assert cache_key(gen, "other", "train") != cache_key(gen, "h", "train")


@pytest.mark.parametrize("damage", ["overwrite", "truncate", "rows"])
def test_a_damaged_latent_cache_is_encoded_again(tmp_path, tiny, run, tiny_data, damage):
    from safetensors.torch import save_file

    from cogrobot.data.dataset import PreparedDataset
    from cogrobot.train.latents import cache_key, cached_latents
    from cogrobot.train.tasks import task_generator

    gen = task_generator("text-to-flow", Assembler(tiny.video_config(), get_registry()), RunDir(run))
    clips = PreparedDataset(tiny_data, "train")
    first = cached_latents(gen, clips, ("flow_video",), cache_root=tmp_path, content_hash="h", log=lambda m: None)
    file = tmp_path / cache_key(gen, "h", "train") / "flow_video.safetensors"
    data = bytearray(file.read_bytes())
    if damage == "overwrite":  # bytes inside the tensor: only the digest in meta.json sees it
        data[-16:] = b"\x00" * 16
        file.write_bytes(bytes(data))
    elif damage == "truncate":
        file.write_bytes(bytes(data[: len(data) // 2]))
    else:  # a readable file of another split's size
        save_file({"latent": first["flow_video"][:1].contiguous()}, str(file))
    logs = []
    again = cached_latents(gen, clips, ("flow_video",), cache_root=tmp_path, content_hash="h", log=logs.append)
    assert any(f"latent cache {file}" in m and "encoding it again" in m for m in logs), logs
    assert torch.equal(again["flow_video"], first["flow_video"])
    logs.clear()
    cached_latents(gen, clips, ("flow_video",), cache_root=tmp_path, content_hash="h", log=logs.append)
    assert logs[-1].startswith("latents reused")  # the rewritten file is whole again


def test_eval_flow_scores_generated_flow_against_zero_flow(tmp_path, run, tiny_data):
    from cogrobot.data.dataset import PreparedDataset
    from cogrobot.io import read_json

    out = tmp_path / "epe.json"
    res = CliRunner().invoke(main, ["eval-flow", "--run", str(run), "--data", str(tiny_data), "--out", str(out)])
    assert res.exit_code == 0, res.output
    r = read_json(out)
    val = PreparedDataset(tiny_data, "val")
    assert r["clips"] == len(val) and "beats zero flow" in res.output
    norm = load_normalizer(tiny_data)
    arrays = open_split(tiny_data, "val")
    zero = [  # the baseline by hand: the mean magnitude of the decoded ground-truth flow
        float(
            np.linalg.norm(
                np.asarray(norm.decode(np.asarray(arrays["flow_video"][i]), float(arrays["max_mag"][i]))), axis=-1
            ).mean()
        )
        for i in range(len(val))
    ]
    assert r["epe_zero_flow"]["mean"] == pytest.approx(np.mean(zero), rel=1e-3)
    diff = r["epe"]["mean"] - r["epe_zero_flow"]["mean"]
    assert r["epe_minus_zero"]["mean"] == pytest.approx(diff, abs=1e-5)
    assert r["epe_autoencoder"]["n"] == len(val) and r["epe_autoencoder"]["mean"] >= 0
    first = r["per_clip"][0]
    assert (first["episode"], first["start"]) == (val[0]["episode"], int(val[0]["start"]))
    pv = tmp_path / "pv" / "flow.png"
    again = CliRunner().invoke(main, ["eval-flow", "--run", str(run), "--out", str(out), "--preview", str(pv)])
    assert again.exit_code == 0, again.output  # data from the run; seeded: the same numbers (to float rounding)
    assert read_json(out)["epe"]["mean"] == pytest.approx(r["epe"]["mean"], rel=1e-5)
    import imageio.v3 as iio

    grid, gif = iio.imread(pv), iio.imread(pv.with_suffix(".gif"), index=None)
    frames, size = val[0]["video"].shape[0], val[0]["video"].shape[-1]
    assert grid.shape[0] > 3 * min(4, len(val)) * 2 * size  # three rows per clip, enlarged twice
    assert gif.shape[0] == frames  # one GIF frame per clip frame
    bad = CliRunner().invoke(main, ["eval-flow", "--run", str(run), "--preview", str(tmp_path / "x.jpg")])
    assert bad.exit_code != 0 and "give a .png or .gif" in bad.output


def test_eval_video_scores_a_run_trained_stage_by_stage(tmp_path, run, tiny_data):
    from cogrobot.data.dataset import PreparedDataset
    from cogrobot.io import read_json

    res = CliRunner().invoke(main, ["eval-video", "--run", str(run), "--clips", "2", "--steps", "2"])
    assert res.exit_code == 0, res.output
    assert res.output.startswith("flow-to-video: 2 clips") and "| Metric |" in res.output
    metrics = read_json(run / "metrics.json")
    assert metrics["n_clips"] == min(2, len(PreparedDataset(tiny_data, "val")))
    m = metrics["metrics"]
    assert m["psnr"]["available"] and m["psnr"]["n"] == metrics["n_clips"]
    assert m["epe"]["available"] and m["psnr_gt_flow"]["available"]  # text-to-flow's flow, and the GT-flow clip
    assert (run / "metrics.md").read_text().startswith("| Metric |")
    # --out: the run's own scores stay; the same models on one clip more are written beside them
    before = (run / "metrics.json").read_bytes()
    more = CliRunner().invoke(
        main, ["eval-video", "--run", str(run), "--clips", "3", "--steps", "2", "--out", str(tmp_path / "o")]
    )
    assert more.exit_code == 0, more.output
    assert (run / "metrics.json").read_bytes() == before and (tmp_path / "o" / "metrics.md").is_file()
    assert read_json(tmp_path / "o" / "metrics.json")["n_clips"] == min(3, len(PreparedDataset(tiny_data, "val")))
    # --set sampling.*: the same models sampled otherwise; compositing where nothing moves that far keeps the
    # observed frame everywhere (a still frame's score) and zero flow (zero flow's EPE); --split: other clips
    common = ["eval-video", "--run", str(run), "--clips", "2", "--steps", "2", "--out", str(tmp_path / "s")]
    still = CliRunner().invoke(main, [*common, "--set", "sampling.static_px=1e6", "--split", "train"])
    assert still.exit_code == 0 and "(train), seed 0, 2 DDIM steps, sampling.static_px=1e6" in still.output, (
        still.output
    )
    m = read_json(tmp_path / "s" / "metrics.json")["metrics"]
    assert m["psnr"]["mean"] == pytest.approx(m["psnr_still"]["mean"], abs=1e-4), m
    assert m["epe"]["mean"] == pytest.approx(m["epe_zero_flow"]["mean"], abs=1e-6) and m["psnr_generated"]["available"]
    for args, says in (
        (
            ["--set", "data.size=32"],
            "--set data.size=32: only these fields apply here: sampling.clips, sampling.flow_steps",
        ),
        (["--set", "sampling.nope=1"], "section 'sampling' has no field 'nope'; valid fields: clips, flow_steps"),
        (["--split", "test"], "unknown split 'test'; valid splits: train, val"),
    ):
        bad = CliRunner().invoke(main, [*common, *args])
        assert bad.exit_code != 0 and says in bad.output and len(bad.output.strip().splitlines()) == 1, bad.output
    empty = tmp_path / "empty"
    (empty / "train" / "autoencoder").mkdir(parents=True)
    bad = CliRunner().invoke(main, ["eval-video", "--run", str(empty)])
    assert bad.exit_code == 2 and "no video model" in bad.output and len(bad.output.strip().splitlines()) == 1


def test_flow_guided_compositing_in_the_planner(run, tiny_data):
    """sampling.static_px: where the predicted flow stays below it, the plan shows the observation itself."""
    from cogrobot.config.evaluation import SamplingConfig
    from cogrobot.control.planner import planner_of

    models = RunDir(run).load_video_models(get_registry())
    frame = open_split(tiny_data, "val")["first_frame"][0]
    plain = planner_of(models, sampling=SamplingConfig(steps=2))
    plain.reset(0, None)
    raw = plain.plan(frame, "task 0", 0)
    assert raw.generated is None
    everywhere = planner_of(models, sampling=SamplingConfig(steps=2, static_px=1e6))  # nothing moves that far
    everywhere.reset(0, None)
    still = everywhere.plan(frame, "task 0", 0)
    assert (still.generated == raw.frames).all() and (still.flow_video == raw.flow_video).all()  # same noise
    assert (still.frames == frame[None]).all()  # every frame the observed one
    assert (everywhere.static_flow(still.flow_video)[1:] == 255).all()  # ... and the plan's flow is zero
    assert (plain.static_flow(raw.flow_video) == raw.flow_video).all()  # no compositing: the flow as it is
    sft = RunDir(run).load_video_models(get_registry(), video_model="sft")
    assert planner_of(sft, sampling=SamplingConfig(static_px=1.0)).static_px == 0.0  # no flow: plans as it is
    # cogrobot eval --static-px: a video planner's threshold instead of its run's; the rest of its sampling stays
    from cogrobot.control.planner import load_planner

    own = load_planner(str(run), get_registry())
    other = load_planner(str(run), get_registry(), static_px=0.7)
    assert other.static_px == 0.7 != own.static_px == models.sampling.static_px and other.flow_steps == own.flow_steps


def test_a_bad_sampling_section_in_a_run_config_is_one_line(tmp_path):
    """The planners read a run's config.yaml sampling section: a bad value names the file and the field."""
    (tmp_path / "config.yaml").write_text("sampling: {static_px: -1}\n")
    with pytest.raises(ConfigError, match=r"config.yaml: field 'sampling.static_px'") as err:
        RunDir(tmp_path).sampling(None)
    assert "\n" not in str(err.value)


def test_a_bad_training_run_config_is_one_line(tmp_path):
    """A training folder's run.yaml is read as a config: a bad value or a missing file names the file."""
    from cogrobot.rundir import TrainDir

    train = TrainDir(tmp_path / "train" / "policy")
    with pytest.raises(ConfigError, match=r"training run config '.*run.yaml' not found"):
        train.trained_config()
    train.config_file.parent.mkdir(parents=True)
    train.config_file.write_text("train: {steps: abc}\n")
    with pytest.raises(ConfigError, match=r"run.yaml: field 'train.steps'") as err:
        train.trained_config()
    assert "\n" not in str(err.value)
