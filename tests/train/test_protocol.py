"""Issue 28's training protocol: augmentation, the cosine schedule, the val split, early
stopping, the DC range and the learnt temperature."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from rigdata.errors import InputError  # noqa: E402
from rigdata.train import trainer  # noqa: E402
from rigdata.train.data import SplitCache, augment, loader, stream  # noqa: E402


def _sample(H=48, W=64, d=5):
    """A sample whose left image is the right one shifted by ``d`` px (x_left = x_right + d)."""
    g = np.random.default_rng(0)
    wide = g.random((3, H, W + d)).astype(np.float32)
    right = torch.from_numpy(wide[:, :, :W].copy())
    left = torch.from_numpy(wide[:, :, d : d + W].copy())
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    w_r = torch.from_numpy(np.stack([xs / 2, ys / 2], -1))  # DP pixel of each right pixel
    disp = torch.full((1, H, W), float(d))
    return {
        "key": "k",
        "left": left,
        "right": right,
        "dp": torch.rand(2, H // 2, W // 2),
        "w_r": w_r,
        "disp": disp,
        "conf": torch.ones(1, H, W),
        "occ": torch.zeros(1, H, W),
    }


def test_a_crop_cuts_every_rectified_map_at_one_window_and_keeps_the_dp_images():
    t = _sample()
    a = augment(t, np.random.default_rng(3), crop=(24, 32))
    assert a["right"].shape == (3, 24, 32) and a["disp"].shape == (1, 24, 32)
    assert a["w_r"].shape == (24, 32, 2) and a["dp"] is t["dp"]
    # the window: where W_r says (W_r is 1/2 of the pixel), the crop's pixels are the sample's
    x0, y0 = int(a["w_r"][0, 0, 0] * 2), int(a["w_r"][0, 0, 1] * 2)
    assert torch.equal(a["right"], t["right"][:, y0 : y0 + 24, x0 : x0 + 32])
    assert torch.equal(a["left"], t["left"][:, y0 : y0 + 24, x0 : x0 + 32])
    # a disparity stays one: the left crop at x + d is the right crop at x (inside the crop)
    d = 5
    assert torch.allclose(a["left"][:, :, : 32 - d], a["right"][:, :, d:])
    # drawn from the generator: the same seed, the same window; another seed, another
    b = augment(t, np.random.default_rng(3), crop=(24, 32))
    assert torch.equal(a["right"], b["right"])
    others = {
        int(augment(t, np.random.default_rng(s), crop=(24, 32))["w_r"][0, 0, 0] * 2)
        for s in range(8)
    }
    assert len(others) > 1
    # larger than the image, or 0: the whole extent
    assert augment(t, np.random.default_rng(0), crop=(0, 0))["right"].shape == (3, 48, 64)
    assert augment(t, np.random.default_rng(0), crop=(96, 200))["right"].shape == (3, 48, 64)


def test_photometric_jitter_differs_per_view_and_stays_in_range():
    t = _sample()
    a = augment(t, np.random.default_rng(1), photometric=True)
    assert float(a["left"].min()) >= 0 and float(a["left"].max()) <= 1
    assert not torch.equal(a["left"], t["left"]) and not torch.equal(a["right"], t["right"])
    # each view its own draw: the two views' ratio to the input is not one map
    ra = (a["right"] + 1e-3) / (t["right"] + 1e-3)
    la = (a["left"] + 1e-3) / (t["left"] + 1e-3)
    assert abs(float(ra.median()) - float(la.median())) > 1e-3
    assert torch.equal(a["disp"], t["disp"]) and torch.equal(a["dp"], t["dp"])


def test_cosine_schedule_warms_up_then_decays_to_the_floor():
    cfg = trainer.TrainConfig(steps=100, lr=1e-3, lr_schedule="cosine", warmup_steps=10)
    lrs = [trainer.lr_at(cfg, s) for s in range(100)]
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)
    assert all(b <= a + 1e-15 for a, b in zip(lrs[9:], lrs[10:]))
    assert lrs[-1] == pytest.approx(1e-4, rel=0.05)  # lr * lr_drop_factor
    step = trainer.TrainConfig(steps=100, lr=1e-3)
    assert trainer.lr_at(step, 74) == 1e-3 and trainer.lr_at(step, 75) == pytest.approx(1e-4)


@pytest.mark.parametrize(
    "kw, key",
    [
        ({"lr_schedule": "linear"}, "lr_schedule"),
        ({"crop_height": 100}, "crop_height"),
        ({"early_stop_patience": 2}, "early_stop_patience"),
        ({"eval_against": "oracle"}, "eval_against"),
        ({"dc_cost": "l2"}, "dc_cost"),
    ],
)
def test_bad_settings_are_refused_by_name(kw, key):
    with pytest.raises(InputError, match=key):
        trainer.TrainConfig(**kw)


def test_a_cropped_augmented_stream_is_the_same_after_a_resume(tiny_shards):
    kw = dict(seed=4, crop=(32, 48), photometric=True)
    full = [b["right"] for b in loader(tiny_shards, "train", 1, 0, **kw)]
    rest = [b["right"] for b in loader(tiny_shards, "train", 1, 0, skip=1, **kw)]
    assert full[0].shape[-2:] == (32, 48)
    assert torch.equal(full[1], rest[0])


@pytest.mark.parametrize("labels", ["rigdata", "sgbm"])
def test_the_cached_stream_is_the_decoded_one_sample_for_sample(tiny_shards, labels):
    # three epochs of the stream (the split decoded once, then replayed from memory, shuffled
    # and augmented) against each epoch decoded from the shards afresh
    kw = dict(seed=3, shuffle=2, labels=labels, crop=(32, 48), photometric=True)
    n = 2  # the tiny split's train samples
    got = stream(tiny_shards, "train", 1, 0, consumed=1, **kw)
    got = [next(got) for _ in range(3 * n - 1)]
    want = [b for e in range(3) for b in loader(tiny_shards, "train", 1, 0, epoch=e, **kw)][1:]
    assert [b["key"] for b in got] == [b["key"] for b in want]
    for g, w in zip(got, want):
        for k in ("left", "right", "dp", "w_r", "disp", "conf", "occ"):
            assert torch.equal(g[k], w[k]), k


def test_a_split_over_the_cache_bound_is_read_every_epoch():
    t = {"key": "a", "x": torch.zeros(1000)}  # 4000 bytes
    c = SplitCache(limit=6000)
    c.add(t)
    c.add(t)  # over the bound: caching given up
    c.finish()
    assert not c.complete and not c.order
    c = SplitCache(limit=10_000)
    c.add(t)
    c.add(t)
    c.finish()
    assert c.complete and len(list(c.samples())) == 2


def test_early_stopping_keeps_the_best_model_and_a_resume_stays_stopped(tiny_shards, tmp_path):
    # a learning rate too small to change the figures: every evaluation ties the first
    cfg = trainer.TrainConfig(
        steps=10,
        lr=1e-12,
        log_every=1,
        checkpoint_every=100,
        workers=0,
        eval_every=1,
        early_stop_patience=2,
        variant="dc-only",
        crop_height=32,
        crop_width=48,
    )
    r = trainer.run(cfg, tiny_shards, tmp_path / "run", progress=False)
    assert r.stopped_early and r.step == 3 and r.best["step"] == 1
    rows = [json.loads(x) for x in (tmp_path / "run/eval.jsonl").read_text().splitlines()]
    assert [x["step"] for x in rows] == [1, 2, 3] and rows[0]["against"] == "rigdata"
    assert (tmp_path / "run/best.pt").is_file()
    from rigdata.train.checkpoint import load_checkpoint

    assert load_checkpoint(tmp_path / "run/best.pt")["step"] == 1
    again = trainer.run(cfg, tiny_shards, tmp_path / "run", resume=True, progress=False)
    assert again.stopped_early and again.step == 3 and not again.losses


def test_a_validation_split_is_packed_verified_and_evaluated(tiny_shards, tmp_path):
    from rigdata.io.jsonio import read_json, schema_errors
    from rigdata.stages import pack

    works = tiny_shards.parent / "work"
    # test_fraction 0.34 as the fixture's pack, and the rest all to val: 0 train
    cfg = pack.PackConfig(test_fraction=0.34, val_fraction=0.66)
    out = tmp_path / "shards"
    pack.run(cfg, [works], out, progress=False)
    idx = read_json(out / "index.json")
    base = read_json(tiny_shards / "index.json")
    assert idx["split"]["test"] == base["split"]["test"]  # a val split moves no test capture
    assert sorted(idx["split"]["val"]) == sorted(base["split"]["train"])
    assert not idx["split"]["train"] and idx["split"]["val_fraction"] == 0.66
    assert not schema_errors(idx, "shard-index") and not pack.verify(out, progress=False)
    assert all(s["name"].startswith(s["split"] + "-") for s in idx["shards"])
    assert {s["split"] for s in idx["shards"]} == {"val", "test"}
    with pytest.raises(InputError, match="val_fraction"):
        pack.PackConfig(test_fraction=0.5, val_fraction=0.6)
    assert pack.split_of("x", 0.0, 0.0) == "train" and pack.split_of("x", 1.0, 0.0) == "test"
    assert pack.split_of("x", 0.0, 1.0) == "val"


@pytest.mark.parametrize("crop", ["100x128", "96", "0x64", "axb"])
def test_train_reference_refuses_a_bad_crop_by_name(tiny_shards, tmp_path, crop):
    from click.testing import CliRunner

    from rigdata.cli import main

    r = CliRunner().invoke(
        main, ["train-reference", str(tiny_shards), "--out", str(tmp_path / "r"), "--crop", crop]
    )
    assert r.exit_code == 2 and "--crop" in r.output and not (tmp_path / "r").exists()


def test_pack_refuses_test_and_val_fractions_over_one(tiny_shards, tmp_path):
    from click.testing import CliRunner

    from rigdata.cli import main

    r = CliRunner().invoke(
        main,
        [
            "pack",
            str(tiny_shards.parent / "work"),
            "-o",
            str(tmp_path / "s"),
            "--test-fraction",
            "0.5",
            "--val-fraction",
            "0.7",
        ],
    )
    assert r.exit_code != 0 and "val_fraction" in r.output and not (tmp_path / "s").exists()
    assert "Traceback" not in r.output


def _random_batch(seed: int) -> dict:
    """A random 48x32 batch of one sample, DP images at half size, W_r the half-size grid."""
    g = torch.Generator().manual_seed(seed)
    return {
        "left": torch.rand(1, 3, 32, 48, generator=g),
        "right": torch.rand(1, 3, 32, 48, generator=g),
        "dp": torch.rand(1, 2, 16, 24, generator=g),
        "w_r": torch.stack(
            torch.meshgrid(torch.arange(48.0) / 2, torch.arange(32.0) / 2, indexing="xy"), -1
        )[None],
    }


def test_the_dc_range_and_a_learnt_temperature():
    from rigdata.train.model import Du2Net, hypotheses

    assert hypotheses(128) == 16 and hypotheses(59.6) == 8 and hypotheses(1) == 1
    m = Du2Net("du2net", max_disp=6, learn_temperature=True)
    b = _random_batch(0)
    o = m(b)
    assert o["ref"].shape == (1, 1, 32, 48) and m.z.numel() == 7
    # the DC soft-argmax stays inside the range: 0..6 hypotheses of 8 px
    assert float(o["dc"].max()) <= 48 + 1e-4
    o["ref"].mean().backward()
    assert m.log_t.grad is not None and torch.isfinite(m.log_t.grad).all()
    with pytest.raises(ValueError, match="max_disp"):
        Du2Net("du2net", max_disp=0)


def test_the_range_from_the_data_is_saved_and_the_checkpoint_rebuilds_the_model(
    tiny_shards, tmp_path
):
    from rigdata.io.shards import confident_disparity_max
    from rigdata.train import evaluate
    from rigdata.train.checkpoint import load_checkpoint, model_from_checkpoint
    from rigdata.train.model import hypotheses

    cfg = trainer.TrainConfig(
        steps=2,
        lr=1e-3,
        workers=0,
        max_disparity_px=0,
        learn_temperature=True,
        variant="dc-only",
    )
    trainer.run(cfg, tiny_shards, tmp_path / "run", progress=False)
    ck = load_checkpoint(tmp_path / "run/checkpoint.pt")
    hi = confident_disparity_max(tiny_shards, "train")
    assert hi and ck["config"]["max_disparity_px"] == pytest.approx(max(8.0, 1.1 * hi), abs=0.1)
    m = model_from_checkpoint(ck, tmp_path / "run/checkpoint.pt")
    assert m.max_disp == hypotheses(ck["config"]["max_disparity_px"]) and m.learn_temperature
    ev = evaluate.run(tmp_path / "run/checkpoint.pt", tiny_shards, "test", progress=False)
    assert ev["samples"] >= 1


def test_a_resume_with_more_steps_keeps_the_runs_lr_batch_and_seed(tiny_shards, tmp_path):
    """``--resume --steps N`` lengthens the schedule only: the run's learning rate, batch size,
    seed and clipping stay what it was started with, unless given again."""
    from click.testing import CliRunner

    from rigdata.cli import main
    from rigdata.train.trainer import load_checkpoint

    run = tmp_path / "run"
    base = ["-q", "train-reference", str(tiny_shards), "--out", str(run)]
    started = ["--steps", "2", "--lr", "1e-3", "--seed", "7", "--grad-clip", "3"]
    r = CliRunner().invoke(main, base + started + ["--checkpoint-every", "1"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, base + ["--resume", "--steps", "3"])
    assert r.exit_code == 0, r.output
    was = load_checkpoint(run / "checkpoint.pt", "cpu")["config"]
    assert (was["steps"], was["lr"], was["seed"], was["grad_clip_norm"]) == (3, 1e-3, 7, 3.0)
    r = CliRunner().invoke(main, base + ["--resume", "--steps", "4", "--lr", "2e-4"])
    assert r.exit_code == 0, r.output
    was = load_checkpoint(run / "checkpoint.pt", "cpu")["config"]
    assert (was["steps"], was["lr"], was["seed"]) == (4, 2e-4, 7)


def test_the_cosine_dc_cost_finds_the_shift_whatever_the_features_scale():
    from rigdata.train.model import COSINE_SCALE, Du2Net, dc_cost, dc_cost_cosine

    g = torch.Generator().manual_seed(3)
    f_l = torch.randn(1, 8, 6, 20, generator=g)
    d_true = 3
    f_r = torch.zeros_like(f_l)
    f_r[..., : 20 - d_true] = f_l[..., d_true:]  # right x sees left x + d
    f_r[..., 20 - d_true :] = torch.randn(1, 8, 6, d_true, generator=g)
    c = dc_cost_cosine(f_l, f_r, max_disp=5)
    assert c.shape == (1, 6, 6, 20)
    inner = c[..., : 20 - 5]
    assert (inner.argmin(1) == d_true).all()
    assert torch.allclose(inner[:, d_true], torch.zeros_like(inner[:, d_true]), atol=1e-5)
    assert float(c.min()) >= -1e-5 and float(c.max()) <= 2 * COSINE_SCALE + 1e-5
    # scale-free: features 100x larger give the same cost; the l1 cost grows 100x
    assert torch.allclose(dc_cost_cosine(100 * f_l, 100 * f_r, 5), c, atol=1e-4)
    assert torch.allclose(dc_cost(100 * f_l, 100 * f_r, 5), 100 * dc_cost(f_l, f_r, 5), rtol=1e-4)
    with pytest.raises(ValueError, match="dc_cost"):
        Du2Net("dc-only", dc_cost="l2")


def test_a_cosine_run_saves_its_cost_and_its_checkpoint_rebuilds_it(tiny_shards, tmp_path):
    from rigdata.train.checkpoint import load_checkpoint, model_from_checkpoint

    cfg = trainer.TrainConfig(
        steps=2, lr=1e-3, workers=0, variant="du2net", dc_cost="cosine", detach_fit=True
    )
    trainer.run(cfg, tiny_shards, tmp_path / "run", progress=False)
    ck = load_checkpoint(tmp_path / "run/checkpoint.pt")
    assert ck["config"]["dc_cost"] == "cosine" and ck["config"]["detach_fit"] is True
    m = model_from_checkpoint(ck, tmp_path / "run/checkpoint.pt")
    assert m.dc_cost == "cosine" and m.detach_fit
    # a checkpoint from before the options: the paper's l1 and fit
    del ck["config"]["dc_cost"], ck["config"]["detach_fit"]
    m = model_from_checkpoint(ck, tmp_path / "run/checkpoint.pt")
    assert m.dc_cost == "l1" and not m.detach_fit


def test_a_detached_fit_sends_no_gradient_from_the_dp_term_into_the_dc_branch():
    from rigdata.train.model import Du2Net

    b = _random_batch(1)
    grads = {}
    for detach in (False, True):
        torch.manual_seed(0)
        m = Du2Net("du2net", max_disp=4, dc_cost="cosine", detach_fit=detach)
        m(b)["dp_fit"].mean().backward()
        grads[detach] = sum(
            float(p.grad.abs().sum()) for p in m.features.parameters() if p.grad is not None
        )
    assert grads[False] > 0 and grads[True] == 0
