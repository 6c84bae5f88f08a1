"""Loader throughput: decoded samples/s per core, 640×480 shards → 512×384 crops, against two same-run baselines.

(a) the plain `webdataset` library reading the same shards sequentially, decoding with the same codecs and
applying the same crop; (b) the decode-only floor: JPEG + EXR decode of the same samples' bytes, already in
memory. Everything runs on one thread (OpenCV and OpenEXR thread pools set to 1). Targets: ≥ 1.0× (a), ≥ 0.8× (b).

    python bench/loader_throughput.py [--samples 48] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import OpenEXR  # noqa: E402
import webdataset as wds  # noqa: E402

from curate.codecs import decode_depth_exr, decode_rgb  # noqa: E402
from curate.config import resolve  # noqa: E402
from curate.run import run  # noqa: E402
from sharding.augment import Augment, crop_resize  # noqa: E402
from sharding.index import read_index  # noqa: E402
from sharding.stream import Stream  # noqa: E402

AUGMENT = Augment(512, 384, fov_scale=(0.8, 1.0), aspect_jitter=(1.0, 1.0), colour=0, blur_prob=0, jpeg_prob=0)


def ours(run_dir: str) -> tuple[int, float]:
    stream = Stream([run_dir], augment=AUGMENT, seed=0)  # reading the manifests is once per process: not timed
    started = time.perf_counter()
    n = sum(1 for _ in stream)
    return n, time.perf_counter() - started


def plain_webdataset(run_dir: str) -> tuple[int, float]:
    urls = [f"{run_dir}/shards/{s['name']}" for s in read_index(run_dir)["shards"]]
    started = time.perf_counter()
    n = 0
    for position, item in enumerate(wds.WebDataset(urls, shardshuffle=False, empty_check=False)):
        rgb, depth = decode_rgb(item["rgb.jpg"]), decode_depth_exr(item["depth.exr"])
        k = np.array(json.loads(item["meta.json"])["intrinsics"])
        crop_resize(rgb, depth, k, 512, 384, np.random.default_rng([0, 0, position, 1]), (0.8, 1.0), (1.0, 1.0))
        n += 1
    return n, time.perf_counter() - started


def decode_floor(run_dir: str) -> tuple[int, float]:
    urls = [f"{run_dir}/shards/{s['name']}" for s in read_index(run_dir)["shards"]]
    blobs = [(item["rgb.jpg"], item["depth.exr"]) for item in wds.WebDataset(urls, shardshuffle=False,
                                                                             empty_check=False)]
    started = time.perf_counter()
    for jpg, exr in blobs:
        decode_rgb(jpg)
        decode_depth_exr(exr)
    return len(blobs), time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=48)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    OpenEXR.set_global_thread_count(1)
    with tempfile.TemporaryDirectory() as directory:
        run_dir = f"{directory}/RUN"
        cfg = resolve("synthetic", run_dir, limit=args.samples, workers=1,
                      sets=["synthetic.resolutions=640x480", "filters.enabled="])
        run(cfg)
        best = {"ours": [], "webdataset": [], "floor": []}
        for _ in range(args.rounds):
            for name, fn in (("ours", ours), ("webdataset", plain_webdataset), ("floor", decode_floor)):
                n, seconds = fn(run_dir)
                best[name].append(n / seconds)
    rate = {name: max(values) for name, values in best.items()}
    print(f"{args.samples} samples, 640x480 → 512x384, one thread, best of {args.rounds}")
    print(f"decode-only floor (JPEG + EXR):   {rate['floor']:7.1f} samples/s")
    print(f"plain webdataset + same decode:   {rate['webdataset']:7.1f} samples/s")
    print(f"curate Stream (random access):    {rate['ours']:7.1f} samples/s")
    print(f"ratio vs webdataset: {rate['ours'] / rate['webdataset']:.2f} (target ≥ 1.0); "
          f"vs floor: {rate['ours'] / rate['floor']:.2f} (target ≥ 0.8)")


if __name__ == "__main__":
    main()
