"""Training: DTU-layout miniature, loss decreases, exact resume, export round trip, CLI."""

import csv
import json

import pytest
import torch
from click.testing import CliRunner

from raymvs_cli.io import dtu as dtu_io
from raymvs_cli.models.config import ModelConfig
from raymvs_cli.train.dataset import MVSDataset
from raymvs_cli.train.loop import TrainConfig, Trainer, learning_rate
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
    from raymvs_cli.errors import RaymvsError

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
    from raymvs_cli.errors import RaymvsError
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
    assert (out["depth"] >= out["ray_start"] - 1e-4).all()
    assert (out["depth"] <= out["ray_end"] + 1e-4).all()
