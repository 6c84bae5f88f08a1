"""The trainer end to end on the CPU: real synthetic shards from the curate pipeline, real checkpoints, the
command lines, exact resume, DDP under torchrun, and learning that shows on held-out data."""

import json
import os
import subprocess
import sys

import pytest

torch = pytest.importorskip("torch")

from tests.conftest import REPO, small_run  # noqa: E402
from train import config  # noqa: E402
from train.eval import evaluate, score_sample  # noqa: E402
from train.train import WeightAverage, encoder_ramp, group_rates, tokens_for_step  # noqa: E402
from train.train import main as train_main  # noqa: E402

# The README's CPU recipe: a ViT-Ti/16 on 64×48 crops with 12 tokens (its 3×4 grid is the crop), small alignment
# samples, no encoder freeze (the tiny encoder starts random: there are no pretrained features to protect) and a
# short EMA; a few steps per second on 2 cores.
TINY = ["model.size=tiny", "data.width=64", "data.height=48", "data.batch_size=4", "data.workers=1",
        "model.tokens=[12,12]", "model.eval_tokens=12", "loss.global_align_resolution=16",
        "loss.local_align_resolutions=[8,6,4]", "loss.local_patches=[4,16,32]", "loss.local_min_points=16",
        "loss.align_anchors=16", "optim.encoder_freeze_steps=0", "optim.encoder_ramp_steps=0", "optim.ema=0.99"]
STAGE1 = os.path.join(REPO, "train", "configs", "stage1.toml")
STAGE2 = os.path.join(REPO, "train", "configs", "stage2.toml")
CORPUS = ("synthetic.resolutions=128x96", "synthetic.frames_per_scene=4")


def _sets(*extra):
    return [x for s in (*TINY, *extra) for x in ("--set", s)]


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("corpus")
    small_run(root / "train", *CORPUS, "synthetic.scenes=32")
    small_run(root / "heldout", *CORPUS, "synthetic.scenes=8", "synthetic.seed=99")
    return root


def test_config_errors_name_the_key_and_the_choices():
    with pytest.raises(config.ConfigError, match="unknown key 'model.sise'.*model.size"):
        config.load(STAGE1, ["model.sise=tiny"])
    with pytest.raises(config.ConfigError, match="model.size='huge'.*'tiny'"):
        config.load(STAGE1, ["model.size=huge"])
    with pytest.raises(config.ConfigError, match="max_steps.*expected int"):
        config.load(STAGE1, ["max_steps=lots"])
    with pytest.raises(config.ConfigError, match="init_from"):
        config.load(STAGE2)
    cfg = config.load(STAGE1, ["data.runs=a,b", "model.tokens=[400, 600]", "optim.lr_decoder=3e-4"])
    assert cfg["data"]["runs"] == ["a", "b"] and cfg["model"]["tokens"] == [400, 600]
    assert cfg["optim"]["lr_decoder"] == 3e-4 and cfg["loss"]["synthetic"]["patch64"] == 1.0
    with pytest.raises(config.ConfigError, match="model.registers is for model.encoder='dinov2'"):
        config.load(STAGE1, ["model.registers=4"])


def test_the_training_image_must_hold_its_token_grid():
    """MoGe's images (0.25–1 Mpx) are larger than their 1200–2500-token grids; a crop smaller than the grid would
    always reach the encoder up-sampled. 512×384 holds only 32×24 patches of 16 px: 2500 tokens need 58×43."""
    with pytest.raises(config.ConfigError, match=r"data.width×data.height = 512×384 .* 43×58 token grid"):
        config.load(STAGE1, ["data.width=512", "data.height=384"])
    with pytest.raises(config.ConfigError, match="data.width×data.height = 64×48"):
        config.load(STAGE1, [*TINY, "model.tokens=[12,24]"])
    assert config.load(STAGE1)["data"]["width"] == 960
    config.load(STAGE1, [*TINY, "model.encoder=dinov2"])  # 3×4 patches of 14 px fit 64×48 too


def test_moges_encoder_warm_up_and_the_papers_halving():
    """configs/train/v1.json: the encoder's factor max(0, min(1, (step − 1000)/1000)); both rates halve every
    20k steps (the paper). The decoder and the Stage-2 fields are never frozen."""
    cfg = config.load(STAGE1)
    assert [encoder_ramp(s, 1000, 1000) for s in (0, 999, 1000, 1500, 2000, 9000)] == [0, 0, 0, 0.5, 1, 1]
    assert group_rates(cfg, 500) == {"encoder": 0.0, "decoder": 1.0, "fields": 1.0}
    assert group_rates(cfg, 1500)["encoder"] == 0.5 and group_rates(cfg, 45000) == {"encoder": 0.25,
                                                                                   "decoder": 0.25, "fields": 0.25}


def test_the_token_schedule_starts_at_the_lowest_count():
    """MoGe's ``low_resolution_training_steps``: the minimum token count first, then drawn from the range."""
    cfg = config.load(STAGE1, ["model.low_token_steps=100"])
    assert {tokens_for_step(cfg, s) for s in range(100)} == {1200}
    later = [tokens_for_step(cfg, s) for s in range(100, 300)]
    assert min(later) >= 1200 and max(later) <= 2500 and len(set(later)) > 50
    assert later == [tokens_for_step(cfg, s) for s in range(100, 300)]  # a function of (seed, step): every rank


def test_the_weight_average_is_moges_ema():
    """torch.optim.swa_utils.AveragedModel with avg 0.999·a + 0.001·p: the first update copies the weights."""
    net = torch.nn.Linear(3, 2)
    ema = WeightAverage(net, 0.9)
    with torch.no_grad():
        net.weight.fill_(1.0)
        ema.update(net)
        assert torch.equal(ema.state_dict(net)["weight"], torch.ones(2, 3))
        net.weight.fill_(3.0)
        ema.update(net)
    assert torch.allclose(ema.state_dict(net)["weight"], torch.full((2, 3), 0.9 * 1 + 0.1 * 3))


def test_the_ray_score_is_for_metric_samples_only():
    """A non-metric sample's relative map has a free shift, so its ray directions are not scored."""
    h, w = 12, 16
    k = torch.tensor([[[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]]])
    from train.ops import depth_to_points

    depth = torch.full((1, h, w), 2.0)
    points = depth_to_points(depth, k)
    out = {"points": points, "metric_points": points, "mask": torch.ones(1, h, w)}
    batch = {"valid": torch.ones(1, h, w, dtype=torch.bool), "depth": depth, "intrinsics": k}
    metric = score_sample(out, {**batch, "metric": torch.tensor([True])}, stage2=True, anchors=16)
    assert metric["ray"][0] == pytest.approx(0.0, abs=1e-6) and metric["metric"][0] == pytest.approx(0, abs=1e-6)
    assert metric["fov"][0] == pytest.approx(0.0, abs=1e-3)  # the focal recovered from a perfect map is the GT's
    relative = score_sample(out, {**batch, "metric": torch.tensor([False])}, stage2=True, anchors=16)
    assert set(relative) == {"relative"}


def test_bad_flags_exit_2_with_the_reason(tmp_path, capsys):
    assert train_main(["--config", STAGE1, "--out", str(tmp_path), "--set", "data.by=shard"]) == 2
    assert "choose one of 'run', 'source', 'focal'" in capsys.readouterr().err
    assert train_main(["--config", STAGE1, "--out", str(tmp_path)]) == 2
    assert "data.runs is empty" in capsys.readouterr().err


@pytest.fixture(scope="module")
def stage1(corpus, tmp_path_factory):
    out = tmp_path_factory.mktemp("stage1")
    code = train_main(["--config", STAGE1, "--out", str(out), *_sets(
        f"data.runs={corpus / 'train'}", "max_steps=300", "log_every=50", "ckpt_every=150",
        "optim.lr_encoder=3e-4", "optim.lr_decoder=1e-3")])
    assert code == 0
    return out


def test_stage1_learns_relative_geometry_on_held_out_scenes(corpus, stage1):
    heldout = [str(corpus / "heldout")]
    before = evaluate(str(stage1 / "ckpt-0.pt"), heldout, anchors=64)
    after = evaluate(str(stage1 / "last.pt"), heldout, anchors=64)
    print("stage 1, held-out, step 0 → 300:", json.dumps(before), json.dumps(after))
    assert set(after) == {"relative", "ray", "ray_recovered", "fov", "samples"}
    assert after["samples"] == before["samples"] >= 10
    assert after["relative"]["abs_rel"] < 0.75 * before["relative"]["abs_rel"], (before, after)
    assert after["relative"]["delta1"] > before["relative"]["delta1"] + 0.1


def test_checkpoints_are_plain_tensors_and_data_and_eval_uses_their_ema(corpus, stage1, tmp_path):
    assert sorted(os.listdir(stage1)) == ["ckpt-0.pt", "ckpt-150.pt", "ckpt-300.pt", "last.pt", "log.jsonl"]
    state = torch.load(stage1 / "last.pt", weights_only=True)
    assert state["step"] == 300 and state["stage"] == 1 and state["ema_updates"] == 300
    assert set(state["ema"]) == set(state["model"])
    assert any(not torch.equal(state["ema"][k], state["model"][k]) for k in state["model"])
    # eval scores the EMA: the raw weights may be anything
    state["model"] = {k: torch.full_like(v, float("nan")) for k, v in state["model"].items()}
    torch.save(state, tmp_path / "ema-only.pt")
    heldout = [str(corpus / "heldout")]
    assert evaluate(str(tmp_path / "ema-only.pt"), heldout, limit=2, anchors=16) == \
        evaluate(str(stage1 / "last.pt"), heldout, limit=2, anchors=16)
    assert state["stream"]["next_batch"] == 300 or state["stream"]["epoch"] > 0
    assert state["config"]["model"]["size"] == "tiny"
    log = [json.loads(line) for line in open(stage1 / "log.jsonl")]
    assert [r["step"] for r in log] == [50, 100, 150, 200, 250, 300]
    assert {"global", "patch4", "patch16", "normal", "edge", "mask", "loader_share"} <= set(log[-1])


def test_stage2_from_the_stage1_checkpoint_lowers_metric_abs_rel(corpus, stage1, tmp_path):
    out = tmp_path / "stage2"
    code = train_main(["--config", STAGE2, "--out", str(out), *_sets(
        f"data.runs={corpus / 'train'}", f"init_from={stage1 / 'last.pt'}", "max_steps=300", "log_every=100",
        "ckpt_every=300", "optim.lr_encoder=1e-4", "optim.lr_decoder=3e-4", "optim.lr_fields=3e-3")])
    assert code == 0
    run = subprocess.run([sys.executable, "-m", "train.eval", "--checkpoint", str(out / "ckpt-0.pt"), "--runs",
                          str(corpus / "heldout"), "--anchors", "64"], capture_output=True, text=True, cwd=REPO,
                         timeout=300)
    assert run.returncode == 0, run.stderr
    before = json.loads(run.stdout)
    after = evaluate(str(out / "last.pt"), [str(corpus / "heldout")], anchors=64)
    print("stage 2, held-out, step 0 → 300:", json.dumps(before), json.dumps(after))
    assert set(before) == {"relative", "metric", "ray", "fov", "samples"}
    assert set(before["ray"]) == {"mae_deg", "pct_3deg"} and set(before["metric"]) == {"abs_rel", "delta1"}
    assert after["metric"]["abs_rel"] < 0.97 * before["metric"]["abs_rel"], (before, after)
    assert after["metric"]["delta1"] > before["metric"]["delta1"] + 0.04, (before, after)
    # the relative model it started from is kept, not destroyed
    assert after["relative"]["abs_rel"] < 1.25 * before["relative"]["abs_rel"]


def _tensors(path):
    return torch.load(path, weights_only=True)["model"]


def test_resume_is_exact_and_the_encoder_waits_for_its_warm_up(corpus, tmp_path):
    common = _sets(f"data.runs={corpus / 'train'}", "data.workers=0", "log_every=1", "ckpt_every=100",
                   "optim.encoder_freeze_steps=6")
    assert train_main(["--config", STAGE1, "--out", str(tmp_path / "whole"), *common, "--set", "max_steps=6"]) == 0
    assert train_main(["--config", STAGE1, "--out", str(tmp_path / "split"), *common, "--set", "max_steps=3"]) == 0
    assert train_main(["--config", STAGE1, "--out", str(tmp_path / "split"), *common, "--set", "max_steps=6"]) == 0
    whole, split = (torch.load(tmp_path / run / "last.pt", weights_only=True) for run in ("whole", "split"))
    for part in ("model", "ema"):
        assert all(torch.equal(whole[part][k], split[part][k]) for k in whole[part]), part
    # MoGe's warm-up: the encoder at rate 0 for its first steps, the decoder learning
    start = _tensors(tmp_path / "whole" / "ckpt-0.pt")
    assert all(torch.equal(start[k], whole["model"][k]) for k in start if k.startswith("encoder."))
    assert not torch.equal(start["stages.0.up.weight"], whole["model"]["stages.0.up.weight"])
    log = [json.loads(line) for line in open(tmp_path / "whole" / "log.jsonl")]
    assert [r["lr_encoder"] for r in log] == [0.0] * 6
    # and resuming under another config is refused, naming what changed
    code = train_main(["--config", STAGE1, "--out", str(tmp_path / "split"), *common, "--set", "max_steps=8",
                       "--set", "optim.lr_decoder=1e-2"])
    assert code == 2


def test_ddp_under_torchrun_on_cpu(corpus, tmp_path):
    """Two gloo ranks train together (each its own disjoint slice of every global batch, see sharding.stream);
    rank 0 writes plain (unwrapped) checkpoints."""
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    run = subprocess.run([*torchrun, "-m", "train", "--config", STAGE1, "--out", str(tmp_path / "ddp"),
                          *_sets(f"data.runs={corpus / 'train'}", "max_steps=3", "log_every=1", "data.workers=0",
                                 "device=cpu")],
                         capture_output=True, text=True, cwd=REPO, timeout=600,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr[-3000:]
    state = torch.load(tmp_path / "ddp" / "last.pt", weights_only=True)
    assert state["step"] == 3 and not any(k.startswith("module.") for k in state["model"])
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert summary["step"] == 3


def test_bf16_autocast_steps(corpus, tmp_path):
    """The mixed-precision path (bf16 autocast on the model, float32 losses) trains, on the CPU here."""
    out = tmp_path / "bf16"
    assert train_main(["--config", STAGE1, "--out", str(out), *_sets(
        f"data.runs={corpus / 'train'}", "max_steps=2", "log_every=1", "data.workers=0", "precision=bf16")]) == 0
    log = [json.loads(line) for line in open(out / "log.jsonl")]
    assert [r["step"] for r in log] == [1, 2] and all(torch.isfinite(torch.tensor(r["loss"])) for r in log)


def test_ddp_ranks_stop_together_on_max_minutes(corpus, tmp_path):
    """A time limit is rank 0's decision for all ranks (a rank that stopped alone would hang the others)."""
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    run = subprocess.run([*torchrun, "-m", "train", "--config", STAGE1, "--out", str(tmp_path / "ddp"),
                          *_sets(f"data.runs={corpus / 'train'}", "max_steps=1000", "max_minutes=0.0001",
                                 "data.workers=0", "device=cpu")],
                         capture_output=True, text=True, cwd=REPO, timeout=180,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr[-3000:]
    assert torch.load(tmp_path / "ddp" / "last.pt", weights_only=True)["step"] == 1


def test_eval_ignores_the_training_mix(corpus, stage1, tmp_path):
    """A checkpoint trained on a weighted mix of two runs evaluates on any one run (eval reads row by row)."""
    state = torch.load(stage1 / "last.pt", weights_only=True)
    state["config"]["data"].update(runs=[str(corpus / "train"), str(corpus / "heldout")], weights=[0.7, 0.3])
    torch.save(state, tmp_path / "mixed.pt")
    assert evaluate(str(tmp_path / "mixed.pt"), [str(corpus / "heldout")], limit=2, anchors=16)["samples"] == 2


def test_training_crops_keep_the_principal_point_at_their_centre(corpus):
    """The FOV crops are centred on the principal point (the synthetic source puts it within 2 % of the image
    centre), not placed anywhere (which moves it by up to a fifth of the width with fov_scale 0.6)."""
    from train.data import make_stream

    def offsets(*extra):
        cfg = config.load(STAGE1, [*TINY, f"data.runs={corpus / 'train'}", *extra])
        batches = iter(make_stream(cfg))
        k = torch.cat([next(batches)["intrinsics"] for _ in range(6)])
        return (k[:, 0, 2] - (64 - 1) / 2).abs().max().item()

    assert offsets() <= 0.02 * 64 + 1
    assert offsets("data.random_crop_position=true") > 4
