"""The benchmark table on small benchmark folders written here in MoGe's evaluation layout, with known geometry
(tilted planes seen by known cameras): a perfect prediction scores AbsRel 0 and δ1 100, the protocol's crop and
caps hold, and the command prints the paper's Table-3 layout and writes JSON."""

import json
import math
import os

import numpy as np
import pytest

torch = pytest.importorskip("torch")
import cv2  # noqa: E402
from PIL import Image, PngImagePlugin  # noqa: E402

from train import benchmarks as B  # noqa: E402

ANCHORS = 64  # two rounds of 64 anchors: exact for these exact fits, and fast on a CPU


def write_depth_png(path, depth):
    """microsoft/MoGe moge/utils/io.py ``write_depth`` (max_range 1e5), transcribed: log code 1…65534 between
    near = max(min, 1e-5) and far = max(1.1·near, min(max, near·1e5)), 0 = NaN, 65535 = inf, near/far as PNG text."""
    finite = np.isfinite(depth)
    near = max(float(depth[finite].min()), 1e-5)
    far = max(near * 1.1, min(float(depth[finite].max()), near * 1e5))
    code = 1 + np.round((np.log(np.nan_to_num(depth, nan=0).clip(near, far) / near) / np.log(far / near)).clip(0, 1)
                        * 65533).astype(np.uint16)
    code[np.isnan(depth)] = 0
    code[np.isinf(depth)] = 65535
    info = PngImagePlugin.PngInfo()
    info.add_text("near", str(near))
    info.add_text("far", str(far))
    Image.fromarray(code).save(path, pnginfo=info, compress_level=7)


def plane_depth(k_norm, width, height, normal, offset, rotation=None):
    """Planar z of the plane n·X = c (camera frame before ``rotation``) seen through normalised K at W×H, the camera
    turned by ``rotation`` (target frame = rotation · source frame)."""
    u = (np.arange(width) + 0.5) / width
    v = (np.arange(height) + 0.5) / height
    uv1 = np.stack([*np.meshgrid(u, v), np.ones((height, width))], -1)
    rays = uv1 @ np.linalg.inv(k_norm).T  # z = 1
    n = (np.eye(3) if rotation is None else rotation) @ np.asarray(normal, dtype=np.float64)
    return offset / (rays @ n)


def write_benchmark(root, name, instances):
    folder = root / name
    lines = []
    for i, (rgb, depth, k_norm) in enumerate(instances):
        inst = folder / f"scene{i}" / "0000"
        os.makedirs(inst)
        cv2.imwrite(str(inst / "image.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        write_depth_png(str(inst / "depth.png"), depth.astype(np.float32))
        (inst / "meta.json").write_text(json.dumps({"intrinsics": k_norm.tolist()}))
        lines.append(f"scene{i}/0000")
    (folder / ".index.txt").write_text("\n".join(lines) + "\n")


PLANES = [((0.1, -0.3, 1.0), 2.5), ((-0.2, 0.1, 1.0), 3.0)]


def _image(width, height, index):
    """Instance ``index``'s image: brightness 100·index + 20 ± 10, so that a predictor can tell the instances apart."""
    noise = np.random.default_rng(index).integers(-10, 11, (height, width, 3))
    return (100 * index + 20 + noise).astype(np.uint8)


def _oracle(planes_by_brightness, scale=1.0):
    """A perfect predictor: the analytic depth of the instance's plane under the sample's target camera and the
    turn MoGe's protocol applies (computed here: the centre ray onto the optical axis). Instances are told apart
    by their brightness."""
    def predict(sample):
        index = int(np.median(sample["rgb"])) // 100
        normal, offset, k_src = planes_by_brightness[index]
        centre = np.linalg.inv(k_src) @ np.array([0.5, 0.5, 1.0])
        axis = np.cross(centre / np.linalg.norm(centre), [0, 0, 1.0])
        angle = math.asin(min(1.0, np.linalg.norm(axis)))
        rotation = cv2.Rodrigues(axis / max(np.linalg.norm(axis), 1e-12) * angle)[0]
        h, w = sample["depth"].shape
        depth = plane_depth(sample["intrinsics"], w, h, normal, offset, rotation) * scale
        return {"relative": 0.5 * depth + 1.0, "metric": depth}
    return predict


def _instances(width, height, k_norm, sky_rows=0, unknown=None):
    out, planes = [], {}
    for i, (normal, offset) in enumerate(PLANES):
        depth = plane_depth(k_norm, width, height, normal, offset)
        if sky_rows:
            depth[:sky_rows] = np.inf
        if unknown is not None:
            depth[unknown] = np.nan
        out.append((_image(width, height, i), depth, k_norm))
        planes[i] = (normal, offset, k_norm)
    return out, planes


def test_a_perfect_prediction_scores_0_and_100_and_a_scaled_one_its_scale(tmp_path):
    """NYUv2 at its native 640×480 (centred principal point, square pixels: the warp is the identity)."""
    w, h = 640, 480
    k = np.array([[518.9 / w, 0, 0.5], [0, 518.9 / h, 0.5], [0, 0, 1]])
    instances, planes = _instances(w, h, k, sky_rows=20, unknown=(slice(100, 140), slice(200, 260)))
    write_benchmark(tmp_path, "NYUv2", instances)
    samples = list(B.benchmark_samples(str(tmp_path), "NYUv2"))
    assert len(samples) == 2
    sample = samples[0][1]
    assert np.allclose(sample["intrinsics"], k)
    assert not sample["valid"][:20].any() and not sample["valid"][100:140, 200:260].any()  # sky, unknown
    assert sample["valid"][200:, :].all()
    perfect = B.score_benchmark(_oracle(planes), str(tmp_path), "NYUv2", anchors=ANCHORS)
    assert perfect["samples"] == 2
    for kind in ("metric", "relative"):
        assert perfect[kind]["abs_rel"] < 1e-4 and perfect[kind]["delta1"] == 1.0, perfect
    scaled = B.score_benchmark(_oracle(planes, 1.1), str(tmp_path), "NYUv2", anchors=ANCHORS)
    assert scaled["metric"]["abs_rel"] == pytest.approx(0.1, abs=1e-3) and scaled["metric"]["delta1"] == 1.0
    assert scaled["relative"]["abs_rel"] < 1e-4  # scale-and-shift aligned away


def test_nyu_depth_is_capped_at_5_m_as_the_paper_protocol():
    k = np.array([[0.8, 0, 0.5], [0, 0.8 * 4 / 3, 0.5], [0, 0, 1]])
    depth = np.linspace(1.0, 8.0, 480)[:, None] * np.ones((1, 640))
    sample = {"rgb": np.zeros((480, 640, 3), np.uint8), "depth": depth.astype(np.float32), "intrinsics": k}
    nyu = B.warp_to_protocol(sample, B.PROTOCOLS["NYUv2"])
    ibims = B.warp_to_protocol(sample, B.PROTOCOLS["iBims-1"])
    assert nyu["depth"][nyu["valid"]].max() <= 5.0 < ibims["depth"][ibims["valid"]].max()


def test_the_warp_recentres_the_principal_point_and_crops_to_square_pixels(tmp_path):
    """KITTI's 750×375 from a 600×240 image with fx ≠ fy and the principal point off centre: the target camera has
    square pixels and a centred principal point, its view lies inside the source image (every target pixel has
    GT), and the warped GT is the plane seen by the turned camera (to nearest-resampling accuracy)."""
    w, h = 600, 240
    k = np.array([[560.0 / w, 0, 340.0 / w], [0, 540.0 / h, 110.0 / h], [0, 0, 1]])
    instances, planes = _instances(w, h, k)
    write_benchmark(tmp_path, "KITTI", instances)
    (_, sample), _ = list(B.benchmark_samples(str(tmp_path), "KITTI"))
    kt = sample["intrinsics"]
    assert sample["depth"].shape == (375, 750) and sample["rgb"].shape == (375, 750, 3)
    assert kt[0, 2] == kt[1, 2] == 0.5 and kt[0, 0] * 750 == pytest.approx(kt[1, 1] * 375)
    assert 1 / kt[0, 0] < 1 / k[0, 0]  # a crop: narrower than the source's horizontal view
    assert sample["valid"][2:-2, 2:-2].all()
    perfect = B.score_benchmark(_oracle(planes), str(tmp_path), "KITTI", anchors=ANCHORS)
    assert perfect["metric"]["abs_rel"] < 2e-3 and perfect["metric"]["delta1"] == 1.0, perfect
    # with the principal point centred and fx ≠ fy the crop is closed-form: the narrower of the two views
    k_centred = np.array([[560.0 / w, 0, 0.5], [0, 540.0 / h, 0.5], [0, 0, 1]])
    _, kt = B.target_camera(k_centred, 750, 375)
    horizontal = min(1 / k_centred[0, 0], 2 / k_centred[1, 1])
    assert kt[0, 0] == pytest.approx(1 / horizontal) and kt[1, 1] == pytest.approx(2 / horizontal)


def test_depth_png_reads_as_moge_writes_it(tmp_path):
    depth = np.array([[1.0, 3.3, np.nan], [100.0, np.inf, 2.0]], dtype=np.float32)
    write_depth_png(str(tmp_path / "d.png"), depth)
    back = B.read_depth_png(str(tmp_path / "d.png"))
    assert np.isnan(back[0, 2]) and np.isposinf(back[1, 1])
    finite = np.isfinite(depth)
    assert np.allclose(back[finite], depth[finite], rtol=2e-4)  # a log step of ln(100)/65533


def _tiny_checkpoint(path, stage):
    from train import config
    from train.model import GeometryModel

    cfg = config.load(None, ["model.size=tiny", "data.width=64", "data.height=48", "model.tokens=[12,12]",
                             "model.eval_tokens=12", *(["stage=2", "init_from=x"] if stage == 2 else [])])
    torch.manual_seed(0)
    model = GeometryModel("tiny")
    torch.save({"model": model.state_dict(), "config": cfg, "stage": stage, "step": 0}, path)


def test_the_command_prints_table3_and_writes_json(tmp_path, capsys):
    from train.eval import main

    w, h = 872, 436
    k = np.array([[0.9, 0, 0.5], [0, 1.8, 0.5], [0, 0, 1]])
    write_benchmark(tmp_path / "bench", "Sintel", _instances(w, h, k)[0][:1])
    w, h = 640, 480
    write_benchmark(tmp_path / "bench", "iBims-1", _instances(w, h, np.array([[0.87, 0, 0.5], [0, 1.16, 0.5],
                                                                            [0, 0, 1]]))[0][:1])
    _tiny_checkpoint(tmp_path / "s1.pt", 1)
    _tiny_checkpoint(tmp_path / "s2.pt", 2)
    out = tmp_path / "table.json"
    code = main(["--checkpoint", f"{tmp_path / 's1.pt'},{tmp_path / 's2.pt'}", "--names", "stage1,stage2",
                 "--benchmarks", str(tmp_path / "bench"), "--out", str(out), "--anchors", str(ANCHORS)])
    assert code == 0
    table = capsys.readouterr().out
    assert "Metric depth" in table and "Relative depth" in table and "Rank" in table
    header = next(line for line in table.splitlines() if line.startswith("Method"))
    assert [c.strip() for c in header.split("|")[1:-2]] == list(B.PROTOCOLS)  # Table 3's columns, in order
    result = json.loads(out.read_text())
    assert set(result) == {"stage1", "stage2"}
    assert result["stage1"]["benchmarks"]["iBims-1"]["metric"] is None  # a Stage-1 model has no metric depth
    assert result["stage2"]["benchmarks"]["Sintel"]["metric"] is None  # Sintel: relative only
    assert result["stage2"]["benchmarks"]["iBims-1"]["samples"] == 1
    assert result["stage2"]["rank"]["metric"] == 1.0
    assert sorted(r["rank"]["relative"] for r in result.values())[0] >= 1.0
    assert main(["--checkpoint", str(tmp_path / "s1.pt"), "--benchmarks", str(tmp_path / "nothing")]) == 2
