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
from train.eval import evaluate  # noqa: E402
from train.train import main as train_main  # noqa: E402

# A ViT-Ti on 64×48 crops with 24 tokens and small alignment samples: a few steps per second on 2 cores.
TINY = ["model.size=tiny", "data.width=64", "data.height=48", "data.batch_size=4", "data.workers=1",
        "model.tokens=[24,24]", "model.eval_tokens=48", "loss.global_align_resolution=16",
        "loss.local_align_resolutions=[8,6,4]", "loss.local_patches=[4,16,32]", "loss.local_min_points=16",
        "loss.align_anchors=16"]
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
    assert set(after) == {"relative", "samples"} and after["samples"] == before["samples"] >= 10
    assert after["relative"]["abs_rel"] < 0.75 * before["relative"]["abs_rel"], (before, after)
    assert after["relative"]["delta1"] > before["relative"]["delta1"] + 0.1


def test_checkpoints_are_plain_tensors_and_data(stage1):
    assert sorted(os.listdir(stage1)) == ["ckpt-0.pt", "ckpt-150.pt", "ckpt-300.pt", "last.pt", "log.jsonl"]
    state = torch.load(stage1 / "last.pt", weights_only=True)
    assert state["step"] == 300 and state["stage"] == 1
    assert state["stream"]["next_batch"] == 300 or state["stream"]["epoch"] > 0
    assert state["config"]["model"]["size"] == "tiny"
    log = [json.loads(line) for line in open(stage1 / "log.jsonl")]
    assert [r["step"] for r in log] == [50, 100, 150, 200, 250, 300]
    assert {"global", "patch4", "patch16", "normal", "edge", "mask", "loader_share"} <= set(log[-1])


def test_stage2_from_the_stage1_checkpoint_lowers_metric_abs_rel(corpus, stage1, tmp_path):
    out = tmp_path / "stage2"
    code = train_main(["--config", STAGE2, "--out", str(out), *_sets(
        f"data.runs={corpus / 'train'}", f"init_from={stage1 / 'last.pt'}", "max_steps=300", "log_every=100",
        "ckpt_every=300", "optim.lr_encoder=1e-4", "optim.lr_decoder=1e-3", "optim.lr_fields=1e-2")])
    assert code == 0
    run = subprocess.run([sys.executable, "-m", "train.eval", "--checkpoint", str(out / "ckpt-0.pt"), "--runs",
                          str(corpus / "heldout"), "--anchors", "64"], capture_output=True, text=True, cwd=REPO,
                         timeout=300)
    assert run.returncode == 0, run.stderr
    before = json.loads(run.stdout)
    after = evaluate(str(out / "last.pt"), [str(corpus / "heldout")], anchors=64)
    print("stage 2, held-out, step 0 → 300:", json.dumps(before), json.dumps(after))
    assert set(before) == {"relative", "metric", "ray", "samples"}
    assert set(before["ray"]) == {"mae_deg", "pct_3deg"} and set(before["metric"]) == {"abs_rel", "delta1"}
    assert after["metric"]["abs_rel"] < 0.97 * before["metric"]["abs_rel"], (before, after)
    assert after["metric"]["delta1"] > before["metric"]["delta1"] + 0.04, (before, after)
    # the relative model it started from is kept, not destroyed
    assert after["relative"]["abs_rel"] < 1.25 * before["relative"]["abs_rel"]


def _tensors(path):
    return torch.load(path, weights_only=True)["model"]


def test_resume_is_exact(corpus, tmp_path):
    common = _sets(f"data.runs={corpus / 'train'}", "data.workers=0", "log_every=1", "ckpt_every=100")
    assert train_main(["--config", STAGE1, "--out", str(tmp_path / "whole"), *common, "--set", "max_steps=6"]) == 0
    assert train_main(["--config", STAGE1, "--out", str(tmp_path / "split"), *common, "--set", "max_steps=3"]) == 0
    assert train_main(["--config", STAGE1, "--out", str(tmp_path / "split"), *common, "--set", "max_steps=6"]) == 0
    whole, split = _tensors(tmp_path / "whole" / "last.pt"), _tensors(tmp_path / "split" / "last.pt")
    assert all(torch.equal(whole[k], split[k]) for k in whole)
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
