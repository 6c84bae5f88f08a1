"""The training stream: exact mixing, disjoint complete ranks and workers, exact resume, safe decoding."""

import shutil

import numpy as np
import pytest

from sharding.augment import Augment
from sharding.format import ShardFormatError
from sharding.stream import Schedule, Stream, StreamError
from tests.conftest import run_cli, small_run


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("stream")
    small_run(base / "a")
    small_run(base / "b", "synthetic.seed=5", "synthetic.scenes=3")
    return str(base / "a"), str(base / "b")


def keys(stream, **kw):
    return [(s["position"], s["key"]) for _, batch in stream.batches(**kw) for s in batch]


@pytest.mark.parametrize("shares", [[0.7, 0.3], [0.5, 0.25, 0.125, 0.125], [0.05, 0.95], [1 / 3] * 3])
def test_every_window_is_within_two_of_its_target(shares):
    rng = np.random.default_rng(len(shares))
    groups, _ = Schedule(np.array(shares), rng.random(len(shares))).draws(0, 5000)
    prefix = np.stack([np.concatenate([[0], np.cumsum(groups == g)]) for g in range(len(shares))])
    for n in (7, 50, 333, 2000):
        counts = prefix[:, n:] - prefix[:, :-n]  # every window of n consecutive positions
        error = np.abs(counts - n * np.array(shares)[:, None]).max()
        assert error <= 2.0, (shares, n, error)


def test_schedule_is_the_same_from_any_start():
    schedule = Schedule(np.array([0.6, 0.3, 0.1]), np.array([0.2, 0.7, 0.4]))
    groups, numbers = schedule.draws(0, 400)
    for start in (1, 17, 250):
        g, j = schedule.draws(start, 100)
        assert g.tolist() == groups[start:start + 100].tolist() and j.tolist() == numbers[start:start + 100].tolist()


def test_weighted_runs_mix_exactly_and_small_runs_repeat_reshuffled(two_runs):
    stream = Stream(list(two_runs), by="run", weights=[0.3, 0.7], decode=False, epoch_size=1000, batch_size=10)
    items = list(stream)
    from_b = [i["key"] for i in items if i["run"] == two_runs[1]]
    assert abs(len(from_b) - 700) <= 2
    assert len(set(from_b)) == 9 and len(from_b) > 9  # run b has 9 samples: they repeat
    first, second = from_b[:9], from_b[9:18]
    assert sorted(first) == sorted(second) and first != second  # every sample once per cycle, new order


def test_same_seed_same_order_other_seed_other_order(two_runs):
    a = keys(Stream(list(two_runs), decode=False, seed=1))
    assert a == keys(Stream(list(two_runs), decode=False, seed=1))
    assert a != keys(Stream(list(two_runs), decode=False, seed=2))


def test_two_ranks_by_two_workers_are_disjoint_and_complete(two_runs):
    seen = []
    for rank in (0, 1):
        for worker in (0, 1):
            stream = Stream(list(two_runs), decode=False, rank=rank, world=2, batch_size=3, seed=4)
            seen.append(keys(stream, worker=worker, num_workers=2))
    positions = [p for part in seen for p, _ in part]
    assert len(positions) == len(set(positions))  # disjoint
    total = Stream(list(two_runs), decode=False, rank=0, world=2, batch_size=3, seed=4)
    assert sorted(positions) == list(range(len(total) * 2 * 3))  # complete
    single = dict(keys(Stream(list(two_runs), decode=False, seed=4, batch_size=1)))
    assert all(single[p] == k for part in seen for p, k in part)  # the same global order


def test_resume_after_k_batches_continues_identically_with_another_worker_count(two_runs):
    def make():
        return Stream(list(two_runs), batch_size=2, seed=3, augment=Augment(64, 48))

    full = keys(make())
    first = make()
    consumed = []
    for index, batch in first.batches():
        consumed += [(s["position"], s["key"]) for s in batch]
        if index == 4:
            break
    state = first.state_dict()
    assert state["next_batch"] == 5
    resumed = make()
    resumed.load_state_dict(state)
    by_batch = {}
    for worker in range(3):
        for index, batch in resumed.batches(worker=worker, num_workers=3):
            by_batch[index] = [(s["position"], s["key"]) for s in batch]
    tail = [item for index in sorted(by_batch) for item in by_batch[index]]
    assert consumed + tail == full


def test_a_corrupt_shard_is_reported_and_skipped_or_raises(two_runs, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(two_runs[0], run)
    victim = sorted((run / "shards").iterdir())[0]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 3])
    stream = Stream([str(run)], seed=0)
    with pytest.warns(UserWarning, match="skipping shard"):
        survivors = list(stream)
    assert len(stream.errors) == 1 and stream.errors[0]["shard"].endswith(victim.name)
    assert 0 < len(survivors) < 18
    with pytest.raises(ShardFormatError, match="truncated"):
        list(Stream([str(run)], seed=0, on_error="raise"))


def test_dropped_keys_from_a_later_filter_are_skipped(two_runs, tmp_path):
    from curate.filtering import refilter

    run = tmp_path / "run"
    shutil.copytree(two_runs[1], run)
    refilter(str(run), ["filters.exposure.max_median=100"])
    from manifests.read import read_manifests

    kept = {r["key"] for r in read_manifests(str(run)).to_pylist() if r["status"] == "kept"}
    assert 0 < len(kept) < 9
    assert {k for _, k in keys(Stream([str(run)], decode=False))} == kept


def test_augmented_k_says_exactly_where_each_depth_value_came_from(two_runs):
    """Crop, resize and aspect jitter change K; K_src · K_aug⁻¹ must map every output pixel centre to within half
    a pixel of the source pixel whose depth it holds (depth is resampled by nearest neighbour, never blended)."""
    augment = Augment(80, 60, fov_scale=(0.4, 1.0), aspect_jitter=(0.8, 1.25), colour=0, blur_prob=0, jpeg_prob=0)
    plain = list(Stream([two_runs[0]], seed=9))
    augmented = list(Stream([two_runs[0]], seed=9, augment=augment))
    assert [s["key"] for s in plain] == [s["key"] for s in augmented]
    for src, out in zip(plain, augmented, strict=True):
        assert out["depth"].shape == (60, 80) and out["rgb"].shape == (60, 80, 3)
        v, u = np.mgrid[0:60, 0:80]
        mapped = np.einsum("ij,jhw->ihw", src["intrinsics"] @ np.linalg.inv(out["intrinsics"]),
                           np.stack([u, v, np.ones_like(u)]).astype(float))
        us, vs = mapped[0], mapped[1]
        h, w = src["depth"].shape
        matched = np.zeros((60, 80), bool)
        for di in (0, 1):
            for dj in (0, 1):
                i, j = np.floor(vs).astype(int) + di, np.floor(us).astype(int) + dj
                near = (np.abs(vs - i) <= 0.5 + 1e-6) & (np.abs(us - j) <= 0.5 + 1e-6)
                near &= (i >= 0) & (i < h) & (j >= 0) & (j < w)
                candidate = src["depth"][np.clip(i, 0, h - 1), np.clip(j, 0, w - 1)]
                same = (candidate == out["depth"]) | (np.isnan(candidate) & np.isnan(out["depth"]))
                matched |= near & same
        assert matched.all(), (src["key"], (~matched).sum())
        assert abs(out["intrinsics"][0, 0] / out["intrinsics"][1, 1] - 1) < 0.35  # aspect jitter: fx ≠ fy, exactly


def test_runs_can_be_fsspec_urls(two_runs):
    local = keys(Stream([two_runs[0]], decode=False))
    assert keys(Stream([f"file://{two_runs[0]}"], decode=False)) == local
    assert next(iter(Stream([f"file://{two_runs[0]}/index.json"])))["rgb"].dtype == np.uint8


def test_bad_arguments_name_what_is_allowed(two_runs):
    with pytest.raises(StreamError, match="run, source, focal"):
        Stream([two_runs[0]], by="camera")
    with pytest.raises(StreamError, match="2 weights for 1 groups"):
        Stream([two_runs[0]], weights=[0.5, 0.5])


def test_cli_stream_prints_the_order_and_the_realised_mix(two_runs):
    import json

    result = run_cli("stream", *two_runs, "--weights", "0.25,0.75", "--count", "40", "--json")
    assert result.returncode == 0, result.stderr
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(lines) == 41 and {"key", "run", "source", "focal_bin"} <= set(lines[0])
    summary = lines[-1]["summary"]
    assert abs(summary[two_runs[1]]["count"] - 30) <= 2 and lines[0]["run"] in two_runs


def test_torch_wrapper_hands_out_batches_in_order_across_workers(two_runs):
    torch = pytest.importorskip("torch")
    from sharding.torch_stream import TorchStream

    dataset = TorchStream(Stream([two_runs[0]], batch_size=3, seed=2, augment=Augment(64, 48)))
    loader = torch.utils.data.DataLoader(dataset, batch_size=None, num_workers=0)
    batches = list(loader)
    assert [b["batch_index"] for b in batches] == list(range(6))
    assert batches[0]["rgb"].shape == (3, 3, 48, 64) and batches[0]["rgb"].dtype == torch.uint8
    assert batches[0]["intrinsics"].shape == (3, 3, 3) and batches[0]["depth"].dtype == torch.float32
    resumed = TorchStream(Stream([two_runs[0]], batch_size=3, seed=2, augment=Augment(64, 48)))
    resumed.load_state_dict(dataset.state_after(2))
    tail = list(torch.utils.data.DataLoader(resumed, batch_size=None, num_workers=2))
    assert [b["key"] for b in tail] == [b["key"] for b in batches[3:]]
