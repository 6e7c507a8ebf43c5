"""Training: DTU-layout miniature, loss decreases, exact resume, export round trip, CLI."""

import csv
import json

import pytest
import torch
from click.testing import CliRunner

from raymvs_cli.io import dtu as dtu_io
from raymvs_cli.models.config import ModelConfig
from raymvs_cli.models.losses import LossWeights
from raymvs_cli.train import TrainConfig, Trainer, learning_rate
from raymvs_cli.train.dataset import MVSDataset
from raymvs_cli.weights import export_weights, load_weights

SMALL = dict(unet_base_channels=8, volume_feature_channels=8, num_depth=16, volume_channels=4)


@pytest.fixture(scope="module")
def mini_dtu(tmp_path_factory):
    """Two scans (2 = train, 3 = val) of 3 views each, written in the exact DTU training layout."""
    from raymvs_cli.synthetic.generate import SynthConfig, generate_scene

    root = tmp_path_factory.mktemp("dtu")
    cfg = SynthConfig(
        views=3,
        width=640,
        height=512,
        supersample=1,
        layout="dtu",
        scale_range=(1.0, 1.0),
        num_objects=(2, 3),
    )
    scene = generate_scene(5, cfg)
    pairs = {v: [(s, 1.0) for s in range(3) if s != v] for v in range(3)}
    dtu_io.write_dtu_cameras(root, scene.views, pairs)
    for scan in (2, 3):
        for v in range(3):
            dtu_io.write_dtu_sample(
                root, scan, v, scene.images[v], scene.depths[v], write_raw=False
            )
    return root


def _trainer(root, run_dir, **over):
    cfg = TrainConfig(
        **{
            **dict(
                batch_size=1,
                crop=(128, 160),
                rays_per_sample=256,
                workers=0,
                val_samples=1,
                val_rays=256,
                checkpoint_every=2,
                log_every=1,
                epochs=2,
                steps_per_epoch=2,
                warmup_steps=0,
                precision="fp32",
            ),
            **over,
        }
    )
    train = MVSDataset(
        root, "dtu", "train", views=3, crop=cfg.crop, lights=(0,), full_res_depth=False
    )
    val = MVSDataset(
        root, "dtu", "val", views=3, crop=cfg.crop, augment=False, lights=(0,), full_res_depth=False
    )
    return Trainer(run_dir, train, val, cfg, ModelConfig(**SMALL))


def test_dtu_layout_dataset_items(mini_dtu):
    ds = MVSDataset(
        mini_dtu, "auto", "train", views=3, crop=(128, 160), lights=(0,), full_res_depth=False
    )
    assert ds.layout == "dtu" and len(ds) == 3  # scan 2 only, 3 reference views, 1 light
    item = ds[0]
    assert item["images"].shape == (3, 3, 128, 160)
    assert item["depth"].shape == (128, 160)
    assert item["K"].shape == (3, 3, 3) and item["cam_from_world"].shape == (3, 4, 4)
    assert 0 < item["depth_min"] < item["depth_max"]
    d = item["depth"][item["depth"] > 0]
    assert d.numel() > 0 and d.min() > 0


def test_one_training_step_decreases_the_loss_on_its_batch(mini_dtu, tmp_path):
    torch.manual_seed(0)
    tr = _trainer(mini_dtu, tmp_path / "run", coarse_noise=0.0, lr=1e-3)
    batch = {k: v[None] for k, v in tr.train_set[0].items()}
    state = tr.generator.get_state()

    def loss_now():
        tr.generator.set_state(state)
        tr.model.train()
        out, gt_rays, gt_coarse, interval = tr._forward(batch, True, 256)
        from raymvs_cli.models.losses import raymvsnet_loss

        out["coarse_depth"] = out["coarse_depth_map"]
        with torch.no_grad():
            return float(raymvsnet_loss(out, gt_rays, gt_coarse, interval)["total"])

    before = loss_now()
    tr.generator.set_state(state)
    tr.train_step(batch)
    after = loss_now()
    assert after < before


def test_resume_continues_the_exact_schedule(mini_dtu, tmp_path):
    torch.manual_seed(0)
    full = _trainer(mini_dtu, tmp_path / "full")
    full.fit()
    torch.manual_seed(0)
    part = _trainer(mini_dtu, tmp_path / "part", max_steps=2)
    part.fit()
    assert part.step == 2 and (tmp_path / "part" / "last.pt").exists()
    # an interrupted run logged a step after its last checkpoint: resuming recomputes it, and
    # the logs must not list it twice
    with open(tmp_path / "part" / "log.csv") as fh:
        last = list(csv.DictReader(fh))[-1]
    with open(tmp_path / "part" / "log.csv", "a", newline="") as fh:
        csv.DictWriter(fh, fieldnames=list(last)).writerow({**last, "step": 3})
    torch.manual_seed(123)  # resuming must not depend on the caller's RNG
    resumed = _trainer(mini_dtu, tmp_path / "part")
    resumed.load(tmp_path / "part" / "last.pt")
    assert resumed.step == 2
    assert resumed.opt.param_groups[0]["lr"] == pytest.approx(
        learning_rate(resumed.cfg, 1, resumed.steps_per_epoch)
    )
    resumed.fit()
    assert resumed.step == full.step == 4
    for (name, a), b in zip(
        full.model.state_dict().items(), resumed.model.state_dict().values(), strict=True
    ):
        assert torch.allclose(a.float(), b.float(), atol=1e-6), name
    rows = (tmp_path / "full" / "log.csv").read_text().splitlines()
    assert len(rows) == 5  # header + 4 steps
    with open(tmp_path / "part" / "log.csv") as fh:
        steps = [int(r["step"]) for r in csv.DictReader(fh)]
    assert steps == [1, 2, 3, 4]
    val = [json.loads(x) for x in (tmp_path / "full" / "val.jsonl").read_text().splitlines()]
    assert len(val) == 2 and "final" in val[-1]["val"]
    assert (tmp_path / "full" / "best.pt").exists() and (
        tmp_path / "full" / "loss_curve.png"
    ).exists()


def _params(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def test_second_phase_trains_the_ray_stage_on_a_frozen_coarse_stage_with_a_weight_average(
    mini_dtu, tmp_path
):
    torch.manual_seed(0)
    first = _trainer(mini_dtu, tmp_path / "p1", max_steps=1)
    first.fit()
    init = torch.load(tmp_path / "p1" / "last.pt", weights_only=True)["model"]
    phase2 = dict(
        init_from=str(tmp_path / "p1" / "last.pt"), freeze=("features", "coarse"), ema_decay=0.8
    )
    tr = _trainer(mini_dtu, tmp_path / "p2", **phase2)
    assert all(torch.equal(v, init[k]) for k, v in tr.model.state_dict().items())
    frozen = {n: _params(getattr(tr.model, n)) for n in ("feature_net", "unet3d")}
    raw = []  # the raw weights after each step, to recompute the average by hand
    tr.fit(lambda r: raw.append(_params(tr.model)))
    assert len(raw) == 4
    for name, before in frozen.items():  # weights and batch-norm statistics unchanged
        after = getattr(tr.model, name).state_dict()
        assert all(torch.equal(v, after[k]) for k, v in before.items()), name
    key = next(k for k in init if k.startswith("ray_field") and k.endswith("weight"))
    assert not torch.equal(raw[-1][key], init[key])  # the ray stage did learn
    expected = init[key].clone()
    for n, w in enumerate(raw, start=1):  # decay ramp min(d, n / (9 + n)), d = 0.8
        d = min(0.8, n / (9 + n))
        expected = d * expected + (1 - d) * w[key]
    last = torch.load(tmp_path / "p2" / "last.pt", weights_only=True)
    assert torch.allclose(last["model"][key], expected, atol=1e-6)
    assert torch.equal(last["train_model"][key], raw[-1][key])
    # what inference loads (best.pt / exported weights) is the average
    model, _ = load_weights(tmp_path / "p2" / "best.pt")
    best = torch.load(tmp_path / "p2" / "best.pt", weights_only=True)
    assert torch.equal(model.state_dict()[key], best["model"][key])
    assert not torch.equal(best["model"][key], best["train_model"][key])
    # an interrupted second phase resumes to the same raw weights and the same average
    torch.manual_seed(1)
    part = _trainer(mini_dtu, tmp_path / "p2b", max_steps=2, **phase2)
    part.fit()
    resumed = _trainer(mini_dtu, tmp_path / "p2b", **phase2)
    resumed.load(tmp_path / "p2b" / "last.pt")
    resumed.fit()
    again = torch.load(tmp_path / "p2b" / "last.pt", weights_only=True)
    for k in ("model", "train_model"):
        for name, v in last[k].items():
            assert torch.allclose(v.float(), again[k][name].float(), atol=1e-6), (k, name)


def test_freeze_rejects_unknown_parts():
    with pytest.raises(ValueError, match="freeze"):
        TrainConfig.from_dict({"freeze": ["coarse", "transformer"]})
    with pytest.raises(ValueError, match="features"):  # the message lists the valid parts
        TrainConfig().with_overrides(freeze=("transformer",))
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(precision="fp16")


def test_train_config_round_trips_through_json():
    cfg = TrainConfig(
        crop=(128, 160),
        val_crop=(512, 640),
        freeze=("features", "coarse"),
        val_abs_thresholds=(1.0, 2.0, 4.0),
        steps_per_epoch=7,
        loss=LossWeights(sdf=0.3, coarse=0.0),
    )
    saved = json.loads(json.dumps(cfg.to_dict()))
    assert saved["loss"] == {
        "sdf": 0.3,
        "position": 0.8,
        "relational": 0.1,
        "coarse": 0.0,
        "photo": 1.0,
        "photo_scale": 0.1,
    }
    assert saved["crop"] == [128, 160]
    again = TrainConfig.from_dict(saved)
    assert again == cfg
    assert isinstance(again.loss, LossWeights) and isinstance(again.val_crop, tuple)
    assert TrainConfig.from_dict(TrainConfig().to_dict()) == TrainConfig()
    assert TrainConfig.from_dict({"loss": {"position": 1.0}}).loss == LossWeights(position=1.0)


def test_train_config_unknown_options_list_the_valid_ones():
    with pytest.raises(ValueError) as exc:
        TrainConfig.from_dict({"epochz": 3})
    msg = str(exc.value)
    assert "\n" not in msg and "epochz" in msg
    assert "valid options" in msg and "rays_per_sample" in msg and "teacher_fraction" in msg
    with pytest.raises(ValueError, match="epochz"):
        TrainConfig().with_overrides(epochz=3)
    with pytest.raises(ValueError, match="LossWeights.*positon.*position"):
        TrainConfig.from_dict({"loss": {"positon": 1.0}})


def test_legacy_geometry_autocast_is_dropped(caplog):
    """Old run folders' config.json and old recipes carry geometry_autocast: it loads (the
    geometry always runs in float32 now), with a warning when it asked for bf16 geometry."""
    with caplog.at_level("WARNING", logger="raymvs_cli.train.config"):
        cfg = TrainConfig.from_dict({"geometry_autocast": False, "epochs": 3})
    assert cfg == TrainConfig(epochs=3) and not caplog.records
    with caplog.at_level("WARNING", logger="raymvs_cli.train.config"):
        cfg = TrainConfig.from_dict({"geometry_autocast": True, "epochs": 3})
    assert cfg == TrainConfig(epochs=3)
    assert any("float32" in r.getMessage() for r in caplog.records)
    assert "geometry_autocast" not in cfg.to_dict()
    with pytest.raises(ValueError, match="geometry_autocast"):  # not an option any more
        TrainConfig().with_overrides(geometry_autocast=False)


def test_train_config_with_settings_parses_by_field_type():
    cfg = TrainConfig().with_settings(
        ["crop=128,160", "freeze=features", "steps_per_epoch=none", "lr=1e-3", "ema_decay=0.9"]
    )
    assert cfg.crop == (128, 160) and cfg.freeze == ("features",)
    assert cfg.steps_per_epoch is None and cfg.lr == 1e-3 and cfg.ema_decay == 0.9
    assert TrainConfig().with_settings(["freeze=features,coarse"]).freeze == ("features", "coarse")
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig().with_settings(["batch_size=two"])
    with pytest.raises(ValueError, match="freeze"):
        TrainConfig().with_settings(["freeze=transformer"])


def test_ray_pixels_match_the_row_major_pixel_grid():
    """The trainer samples the coarse depth at every pixel (row-major, (u, v)) and turns the
    chosen flat indices back into pixel centres: the layout of the meshgrid it used to build."""
    from raymvs_cli.train.rays import pixel_rays, ray_pixels

    H, W = 3, 5
    grid = pixel_rays(2, H, W, torch.device("cpu"))
    u, v = torch.meshgrid(
        torch.arange(W, dtype=torch.float32), torch.arange(H, dtype=torch.float32), indexing="xy"
    )
    old = torch.stack([u, v], -1).reshape(1, -1, 2).expand(2, -1, -1)
    assert grid.shape == (2, H * W, 2) and grid.dtype == torch.float32
    assert torch.equal(grid, old)
    assert grid[0, 7].tolist() == [2.0, 1.0]  # flat index 7 = row 1, column 2
    idx = torch.tensor([[0, 4, 5, 14], [7, 7, 1, 10]])
    uv = ray_pixels(idx, W)
    assert uv.tolist()[0] == [[0.0, 0.0], [4.0, 0.0], [0.0, 1.0], [4.0, 2.0]]
    assert torch.equal(uv, torch.stack([grid[b, idx[b]] for b in range(2)]))


def test_ray_choices_on_a_hand_case():
    from raymvs_cli.train.rays import select_rays, validation_rays

    gt = torch.zeros(2, 4, 4)
    gt[0, 1, 2] = gt[0, 3, 0] = 5.0  # sample 0: two pixels with GT (flat 6 and 12)
    gt[1] = 5.0
    edges = torch.zeros(2, 4, 4, dtype=torch.bool)
    g = torch.Generator().manual_seed(0)
    idx = select_rays(gt, edges, None, torch.ones(2), 2, g)
    assert idx.shape == (2, 2) and sorted(idx[0].tolist()) == [6, 12]  # never a pixel without GT
    idx = select_rays(gt, edges, None, torch.ones(2), 5, g)  # more rays than GT pixels
    assert idx.shape == (2, 5) and set(idx[0].tolist()) <= {6, 12}
    coarse = gt.clone()
    coarse[1, 0, 0] = 50.0  # one hard pixel (flat 0) and one edge (flat 10): both preferred
    edges[1, 2, 2] = True
    picks = torch.cat(
        [select_rays(gt, edges, coarse, torch.ones(2), 1, g, 1000.0, 1000.0) for _ in range(200)],
        dim=1,
    )
    counts = torch.bincount(picks[1], minlength=16)
    assert counts[0] > 50 and counts[10] > 50 and counts[0] + counts[10] > 190
    a = validation_rays(2, 4, 4, 6, torch.device("cpu"))
    assert torch.equal(a, validation_rays(2, 4, 4, 6, torch.device("cpu")))  # fixed subset
    assert a.shape == (2, 6) and all(len(set(r.tolist())) == 6 for r in a)
    g = torch.Generator().manual_seed(12345)
    assert a[1].tolist() == [torch.randperm(16, generator=g)[:6] for _ in range(2)][1].tolist()


def test_losses_without_sdf_head_take_k_from_the_data(monkeypatch):
    """Without the SDF head nothing needs K (there is no SDF to supervise); with it, K is the
    width of the predicted SDF, whatever num_samples the model has."""
    from raymvs_cli.models import losses
    from raymvs_cli.models.raymvsnet import RayMVSNet

    torch.manual_seed(0)
    cfg = ModelConfig(**SMALL, num_samples=8, use_sdf_head=False)
    model = RayMVSNet(cfg).train()
    images = torch.rand(1, 3, 3, 32, 32)
    K = torch.tensor([[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]]).expand(1, 3, 3, 3)
    T = torch.eye(4).expand(1, 3, 4, 4).clone()
    T[0, 1, 0, 3], T[0, 2, 0, 3] = -0.2, 0.2
    dmin, dmax = torch.tensor([3.0]), torch.tensor([7.0])
    out = model(images, K, T, dmin, dmax, rays=torch.randint(0, 32 * 32, (1, 64)))
    assert "sdf" not in out
    gt = torch.full((1, 64), 5.0)

    def no_sdf_gt(*args, **kw):
        raise AssertionError("SDF ground truth computed without an SDF head")

    with monkeypatch.context() as m:
        m.setattr(losses, "sdf_ground_truth", no_sdf_gt)
        terms = losses.raymvsnet_loss(out, gt, torch.full((1, 8, 8), 5.0), dmax - dmin)
    assert float(terms["sdf"]) == 0.0 and float(terms["relational"]) == 0.0
    assert torch.isfinite(terms["total"])
    terms["total"].backward()
    # with an SDF of 8 samples the SDF term is computed on 8 samples
    rays = {k: out[k].detach() for k in ("l", "ray_start", "ray_end", "coarse_depth")}
    s_gt, _ = losses.sdf_ground_truth(gt, rays["ray_start"], rays["ray_end"], 8)
    rays["sdf"] = s_gt + 0.25
    terms = losses.raymvsnet_loss(rays, gt, torch.full((1, 8, 8), 5.0), dmax - dmin)
    assert float(terms["sdf"]) == pytest.approx(8 * 0.25)


def test_learning_rate_schedule_matches_the_paper():
    cfg = TrainConfig(lr=5e-4, warmup_steps=0)
    assert learning_rate(cfg, 0, 10) == 5e-4
    assert learning_rate(cfg, 19, 10) == 5e-4  # epochs 0 and 1
    assert learning_rate(cfg, 20, 10) == pytest.approx(5e-4 * 0.9)
    assert learning_rate(cfg, 45, 10) == pytest.approx(5e-4 * 0.81)


def test_export_loads_strictly_and_reproduces_outputs(tmp_path):
    from raymvs_cli.models.raymvsnet import RayMVSNet

    torch.manual_seed(0)
    model = RayMVSNet(ModelConfig(**SMALL)).eval()
    for p in model.parameters():
        p.data.add_(0.01 * torch.randn_like(p))
    export_weights(tmp_path / "w.pt", model, {"note": "test"})
    loaded, meta = load_weights(tmp_path / "w.pt")
    assert meta["note"] == "test"
    images = torch.rand(1, 3, 3, 32, 48)
    K = torch.tensor([[40.0, 0, 24], [0, 40.0, 16], [0, 0, 1]]).expand(1, 3, 3, 3)
    T = torch.eye(4).expand(1, 3, 4, 4).clone()
    T[0, 1, 0, 3], T[0, 2, 0, 3] = -0.2, 0.2
    args = (images, K, T, torch.tensor([2.0]), torch.tensor([6.0]))
    with torch.inference_mode():
        a, b = model(*args), loaded(*args)
    assert torch.equal(a["depth"], b["depth"]) and torch.equal(a["sdf"], b["sdf"])


def test_corrupt_or_mismatched_weights_give_clear_errors(tmp_path):
    from raymvs_cli.core.errors import RaymvsError

    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(RaymvsError, match="bad.pt"):
        load_weights(bad)
    torch.save({"model": {"x": torch.zeros(1)}, "model_config": {}}, tmp_path / "m.pt")
    with pytest.raises(RaymvsError, match="do not match"):
        load_weights(tmp_path / "m.pt")
    with pytest.raises(RaymvsError, match="not found"):
        load_weights(tmp_path / "missing.pt")


def test_train_cli_runs_and_rejects_typos(mini_dtu, tmp_path):
    from raymvs_cli.cli import cli

    runner = CliRunner()
    res = runner.invoke(
        cli,
        [
            "train",
            "--dataset",
            "dtu",
            "--data-root",
            str(mini_dtu),
            "--model-option",
            "ray_modle=lstm",
            "--out",
            str(tmp_path / "r"),
        ],
    )
    assert res.exit_code != 0 and "ray_modle" in str(res.exception or res.output)
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        "[train]\nbatch_size = 1\nsteps_per_epoch = 1\nepochs = 1\nworkers = 0\n"
        "precision = 'fp32'\nval_samples = 1\nval_rays = 64\nrays_per_sample = 64\n"
        "[model]\nunet_base_channels = 8\nnum_depth = 16\n"
    )
    res = runner.invoke(
        cli,
        [
            "train",
            "--dataset",
            "dtu",
            "--data-root",
            str(mini_dtu),
            "--config",
            str(cfg),
            "--crop",
            "128x160",
            "--out",
            str(tmp_path / "r"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert (tmp_path / "r" / "last.pt").exists() and (tmp_path / "r" / "epoch_000.pt").exists()
    res = runner.invoke(cli, ["train", "--resume", str(tmp_path / "r"), "--epochs", "2"])
    assert res.exit_code == 0, res.output
    assert len((tmp_path / "r" / "val.jsonl").read_text().splitlines()) == 2


def test_train_cli_fine_tunes_from_weights(mini_dtu, tmp_path):
    """--init-from takes the model config of the weights it starts from; --freeze without it,
    or a broken weights file, is a one-line error."""
    from raymvs_cli.cli import cli
    from raymvs_cli.core.errors import RaymvsError
    from raymvs_cli.models.raymvsnet import RayMVSNet

    torch.manual_seed(0)
    export_weights(tmp_path / "w.pt", RayMVSNet(ModelConfig(**SMALL)), {})
    runner = CliRunner()
    base = ["train", "--dataset", "dtu", "--data-root", str(mini_dtu), "--crop", "128x160"]
    small = ["--batch-size", "1", "--steps-per-epoch", "1", "--epochs", "1", "--workers", "0"]
    small += ["--precision", "fp32", "--rays", "64"]
    res = runner.invoke(cli, [*base, "--freeze", "coarse", "--out", str(tmp_path / "a")])
    assert res.exit_code != 0 and "--init-from" in str(res.exception or res.output)
    (tmp_path / "bad.pt").write_bytes(b"junk")
    res = runner.invoke(cli, [*base, "--init-from", str(tmp_path / "bad.pt"), "--out", "x"])
    assert res.exit_code != 0 and "bad.pt" in str(res.exception or res.output)
    assert isinstance(res.exception, RaymvsError | SystemExit)  # a one-line error, not a crash
    res = runner.invoke(
        cli,
        [
            *base,
            *small,
            "--init-from",
            str(tmp_path / "w.pt"),
            "--freeze",
            "features",
            "--freeze",
            "coarse",
            "--ema",
            "0.9",
            "--out",
            str(tmp_path / "r"),
        ],
    )
    assert res.exit_code == 0, res.output
    saved = json.loads((tmp_path / "r" / "config.json").read_text())
    assert saved["model"]["unet_base_channels"] == SMALL["unet_base_channels"]
    assert saved["train"]["freeze"] == ["features", "coarse"]
    assert saved["train"]["ema_decay"] == 0.9
    start = torch.load(tmp_path / "w.pt", weights_only=True)["model"]
    after = torch.load(tmp_path / "r" / "last.pt", weights_only=True)["train_model"]
    assert all(torch.equal(start[k], after[k]) for k in start if k.startswith("feature_net"))


def test_shipped_default_weights_load_strictly_and_run():
    """The packaged weights load with weights_only=True / strict=True, carry their recipe
    metadata, and give finite depths inside the sampled ranges."""
    from raymvs_cli.weights import DEFAULT_WEIGHTS

    assert DEFAULT_WEIGHTS.is_file() and DEFAULT_WEIGHTS.stat().st_size < 20e6
    model, meta = load_weights(None)
    assert meta["recipe"].startswith("python weights_recipe/recipe.py")
    assert {"coarse", "final"} <= set(meta["final_eval"])
    images = torch.rand(1, 3, 3, 48, 64)
    K = torch.tensor([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]]).expand(1, 3, 3, 3)
    T = torch.eye(4).expand(1, 3, 4, 4).clone()
    T[0, 1, 0, 3], T[0, 2, 0, 3] = -0.3, 0.3
    with torch.inference_mode():
        out = model(images, K, T, torch.tensor([3.0]), torch.tensor([8.0]))
    assert torch.isfinite(out["depth"]).all()
    field = out.get("depth_field", out["depth"])  # the ray field's depth, before a photo gate
    assert (field >= out["ray_start"] - 1e-4).all()
    assert (field <= out["ray_end"] + 1e-4).all()
    if model.config.photo_search:  # the gated depth: inside the photometric search's span
        span = model.config.photo_half_range * out["interval"]
        assert ((out["depth"] - out["coarse_depth_full"]).abs() <= span + 1e-4).all()


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_train_on_a_missing_gpu_fails_before_any_work(tmp_path, capsys):
    from raymvs_cli.cli import main

    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        main(["train", "--generate", "2", "--device", "cuda", "--out", str(out)])
    err = capsys.readouterr().err
    assert exc.value.code == 1
    assert "no CUDA GPU" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()  # nothing rendered, nothing written


def test_a_shallower_ray_stage_starts_from_the_first_layers_of_the_initial_weights(
    mini_dtu, tmp_path
):
    torch.manual_seed(0)
    first = _trainer(mini_dtu, tmp_path / "deep", max_steps=1)  # 4 transformer layers
    first.fit()
    init = torch.load(tmp_path / "deep" / "last.pt", weights_only=True)["model"]
    cfg = TrainConfig(
        batch_size=1, crop=(128, 160), rays_per_sample=256, workers=0, val_samples=1,
        val_rays=256, epochs=1, steps_per_epoch=1, warmup_steps=0, precision="fp32",
        init_from=str(tmp_path / "deep" / "last.pt"),
    )  # fmt: skip
    train = MVSDataset(
        mini_dtu, "dtu", "train", views=3, crop=cfg.crop, lights=(0,), full_res_depth=False
    )
    shallow = ModelConfig(**SMALL, transformer_layers=2, num_samples=8)
    tr = Trainer(tmp_path / "shallow", train, None, cfg, shallow)
    own = tr.model.state_dict()
    assert not any(k.startswith("epipolar_transformer.layers.2.") for k in own)
    assert all(torch.equal(v, init[k]) for k, v in own.items())  # every kept tensor as it was
