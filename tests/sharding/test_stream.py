"""The training stream: exact mixing, disjoint complete ranks and workers, exact resume, safe decoding."""

import os
import shutil

import numpy as np
import pytest

from manifests.read import read_manifests
from sharding.augment import Augment
from sharding.catalogue import NO_CRC
from sharding.format import ShardFormatError
from sharding.shard_io import ShardCache, ShardReader
from sharding.stream import Schedule, Stream, StreamError, StreamOptions
from tests.conftest import huge_png_header, run_cli, small_run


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


def test_a_truncated_shard_loses_only_the_samples_past_the_cut_each_named(two_runs, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(two_runs[0], run)
    victim = sorted((run / "shards").iterdir())[0]
    cut = victim.stat().st_size // 3
    victim.write_bytes(victim.read_bytes()[:cut])
    rows = [r for r in read_manifests(str(run)).to_pylist() if r["shard"] == victim.name]
    lost = {r["key"] for r in rows if r["offset"] + r["size"] > cut}
    stream = Stream([str(run)], seed=0)
    with pytest.warns(UserWarning, match="skipping damaged sample"):
        survivors = list(stream)
    assert lost and {e["key"] for e in stream.errors} == lost
    assert all(e["shard"].endswith(victim.name) and "truncated" in e["error"] for e in stream.errors)
    assert len(survivors) == 18 - len(lost)
    with pytest.raises(ShardFormatError, match="truncated"):
        list(Stream([str(run)], seed=0, on_error="raise"))


def test_dropped_keys_from_a_later_filter_are_skipped(two_runs, tmp_path):
    from curate.filtering import refilter

    run = tmp_path / "run"
    shutil.copytree(two_runs[1], run)
    refilter(str(run), ["filters.exposure.max_median=100"])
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
    with pytest.raises(StreamError, match=r"stream.max_open=0: an integer ≥ 1"):
        Stream([two_runs[0]], max_open=0)
    with pytest.raises(StreamError, match="allowed keys: stream.block_bytes, stream.max_open"):
        StreamOptions.from_sets(["stream.cache_size=1"])
    assert StreamOptions.from_sets(["stream.cache_bytes=16e9", "stream.verify=false"]) == StreamOptions(
        cache_bytes=16_000_000_000, verify=False)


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


def test_persistent_workers_start_each_epoch_where_the_main_process_says(two_runs):
    """Workers that outlive an epoch hold a copy of the stream made when they were forked: the epoch and the
    resume point set afterwards in the main process must still reach them."""
    torch = pytest.importorskip("torch")
    from sharding.torch_stream import TorchStream

    def stream():
        return Stream([two_runs[0]], batch_size=3, seed=2, augment=Augment(32, 24))

    def expected(epoch, start=0):
        reference = stream()
        reference.set_epoch(epoch)
        return [[s["key"] for s in batch] for _, batch in reference.batches()][start:]

    dataset = TorchStream(stream())
    loader = dataset.loader(num_workers=2)
    assert loader.persistent_workers
    assert [b["key"] for b in loader] == expected(0)
    workers = loader._iterator._workers
    dataset.set_epoch(1)
    assert [b["key"] for b in loader] == expected(1) != expected(0)
    dataset.load_state_dict(dataset.state_after(2))  # resume inside epoch 1
    assert [b["key"] for b in loader] == expected(1, start=3)
    dataset.stream.set_epoch(2)  # set on the stream itself: the loader hands it over when the epoch starts
    assert [b["key"] for b in loader] == expected(2)
    assert loader._iterator._workers == workers and all(w.is_alive() for w in workers)  # never forked again
    single = TorchStream(stream())  # one worker: its copy of the stream counts the batches it made itself
    one = single.loader(num_workers=1)
    assert [b["key"] for b in one] == expected(0)
    single.set_epoch(1)
    assert [b["key"] for b in one] == expected(1)
    assert [b["key"] for b in one] == expected(1)  # iterated again as it is: the same epoch again
    direct = TorchStream(stream())  # a stream changed directly, then forked: its workers keep what they were given
    direct.stream.load_state_dict({**direct.state_dict(), "epoch": 1, "next_batch": 2})
    plain = torch.utils.data.DataLoader(direct, batch_size=None, num_workers=2)
    assert [b["key"] for b in plain] == expected(1, start=2)


# ------------------------------------------------------------------------------------- shard-local order, I/O


@pytest.fixture(scope="module")
def many_shards(tmp_path_factory):
    """18 samples in 9 shards of 1–3 samples."""
    out = tmp_path_factory.mktemp("many") / "RUN"
    small_run(out, "shard.max_bytes=30000")
    return str(out)


def order_of(stream):
    return stream.rows_at(np.arange(len(stream.catalogue)))


def shard_bytes(run):
    folder = os.path.join(run, "shards")
    return {name: os.path.getsize(os.path.join(folder, name)) for name in os.listdir(folder)}


def test_rows_at_any_positions_agree_with_the_batches_the_stream_yields(many_shards):
    """The stream finds the rows of many batches in one pass (and of positions in several draw blocks): the rows
    of any positions, in any order, are those of each position alone, and the batches yield them."""
    stream = Stream([many_shards], decode=False, seed=5, batch_size=2, epoch_size=9000, block_bytes=40000)
    everything = stream.rows_at(np.arange(9000))  # 9000 positions: three draw blocks of 4096
    picked = np.random.default_rng(0).permutation(9000)[:500]
    assert stream.rows_at(picked).tolist() == everything[picked].tolist()
    assert stream.rows_at(np.array([], np.int64)).tolist() == []
    assert [int(stream.rows_at(np.array([p]))[0]) for p in picked[:40]] == everything[picked[:40]].tolist()
    cat = stream.catalogue
    yielded = [s["key"] for worker in (0, 1) for _, samples in stream.batches(worker, 2) for s in samples]
    expected = [cat.key_of(r) for w in (0, 1) for b in range(w, len(stream), 2) for r in everything[2 * b: 2 * b + 2]]
    assert yielded == expected


@pytest.mark.parametrize("shards_per_block", [1, 2, 3])
def test_an_epoch_is_every_sample_once_in_blocks_of_block_bytes(many_shards, shards_per_block):
    sizes = shard_bytes(many_shards)
    block_bytes = shards_per_block * max(sizes.values())
    stream = Stream([many_shards], decode=False, seed=1, block_bytes=block_bytes)
    rows = order_of(stream)
    assert sorted(rows.tolist()) == list(range(18))  # a permutation of the catalogue
    cat = stream.catalogue
    shard_of, counts = cat.shard, np.bincount(cat.shard)
    open_shards, seen, blocks = set(), {}, 0
    for row in rows:  # the epoch is a sequence of blocks, each all the samples of shards that fit block_bytes
        shard = int(shard_of[row])
        open_shards.add(shard)
        seen[shard] = seen.get(shard, 0) + 1
        held = sorted(sizes[cat.shard_names[s]] for s in open_shards)
        assert sum(held[:-1]) < block_bytes  # a block starts when the shards before it reach block_bytes
        if all(seen[s] == counts[s] for s in open_shards):
            open_shards.clear()
            blocks += 1
    assert blocks >= 9 // (shards_per_block + 1)
    other_epoch = Stream([many_shards], decode=False, seed=1, block_bytes=block_bytes)
    other_epoch.set_epoch(1)
    assert order_of(other_epoch).tolist() != rows.tolist()
    assert order_of(Stream([many_shards], decode=False, seed=2, block_bytes=block_bytes)).tolist() != rows.tolist()


def test_a_corpus_within_one_block_is_fully_shuffled_and_a_state_remembers_the_block_size(many_shards):
    full = Stream([many_shards], decode=False, seed=1)  # 18 small samples: far less than the default block
    rows = order_of(full)
    assert sorted(rows.tolist()) == list(range(18))
    assert np.count_nonzero(np.diff(full.catalogue.shard[rows]) != 0) >= 10  # jumps between shards nearly always
    assert order_of(Stream([many_shards], decode=False, seed=1, block_bytes=0)).tolist() == rows.tolist()
    one_each = Stream([many_shards], decode=False, seed=1, block_bytes=1)  # every shard a block
    assert np.count_nonzero(np.diff(one_each.catalogue.shard[order_of(one_each)]) != 0) == 8
    with pytest.raises(StreamError, match="block_bytes=4294967296"):
        one_each.load_state_dict(full.state_dict())


def test_weighted_mixing_stays_exact_with_shard_local_order(two_runs):
    stream = Stream(list(two_runs), by="run", weights=[0.3, 0.7], decode=False, epoch_size=600, block_bytes=1)
    groups = stream.catalogue.run[order_of_positions(stream, 600)]
    prefix = np.concatenate([[0], np.cumsum(groups == 1)])
    for n in (5, 40, 300):
        assert np.abs(prefix[n:] - prefix[:-n] - 0.7 * n).max() <= 2.0


def order_of_positions(stream, n):
    return stream.rows_at(np.arange(n))


def shard_descriptors(folder):
    fd_dir = "/proc/self/fd"
    found = 0
    for name in os.listdir(fd_dir):
        try:
            found += os.readlink(os.path.join(fd_dir, name)).startswith(folder)
        except OSError:
            continue
    return found


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="counts descriptors through /proc")
def test_open_shards_never_exceed_max_open(many_shards):
    stream = Stream([many_shards], seed=0, max_open=2, block_bytes=3 * max(shard_bytes(many_shards).values()))
    folder = os.path.join(many_shards, "shards")
    peak = 0
    for _ in stream:
        peak = max(peak, shard_descriptors(folder))
    assert peak == 2 and shard_descriptors(folder) == 0  # an epoch releases them all


def flip_member(run, ext, index=0):
    """Flip one byte in the middle of the index-th ``ext`` member of the run's shards; returns (key, shard name)."""
    import tarfile

    found = []
    for name in sorted(os.listdir(os.path.join(run, "shards"))):
        with tarfile.open(os.path.join(run, "shards", name)) as tar:
            found += [(name, m) for m in tar.getmembers() if m.name.endswith(ext)]
    name, member = found[index]
    path = os.path.join(run, "shards", name)
    data = bytearray(open(path, "rb").read())
    data[member.offset_data + member.size // 2] ^= 0x04
    open(path, "wb").write(bytes(data))
    return member.name.rsplit(".", 2)[0], name


def test_a_flipped_byte_in_a_jpeg_an_exr_or_a_meta_json_is_named_and_costs_no_neighbour(many_shards, tmp_path):
    run = str(tmp_path / "RUN")
    shutil.copytree(many_shards, run)
    damaged = {flip_member(run, "rgb.jpg", 0), flip_member(run, "depth.exr", 5), flip_member(run, "meta.json", 11)}
    stream = Stream([run], seed=0)
    with pytest.warns(UserWarning, match="crc32 mismatch"):
        samples = list(stream)
    assert {(e["key"], os.path.basename(e["shard"])) for e in stream.errors} == damaged
    assert all("crc32 mismatch" in e["error"] for e in stream.errors) and len(samples) == 15
    unchecked = Stream([run], seed=0, verify=False)  # without the check, a flipped byte is silent garbage
    with pytest.warns(UserWarning):
        assert len(list(unchecked)) >= 16
    with pytest.raises(ShardFormatError, match="crc32 mismatch"):
        list(Stream([run], seed=0, on_error="raise"))


def test_any_exception_of_one_sample_costs_that_sample_only(many_shards, tmp_path):
    """Hostile bytes can raise what no decoder names: a meta.json of nothing but "[" (valid length, no crc32
    check) makes Python's JSON parser recurse until RecursionError; an augment can fail on one odd sample."""
    import tarfile

    run = str(tmp_path / "RUN")
    shutil.copytree(many_shards, run)
    hostile = {}
    for index, ext, payload in ((2, ".meta.json", lambda n: b"[" * n),
                                (5, ".rgb.jpg", lambda n: huge_png_header(60_000, 60_000).ljust(n, b"\0"))):
        path = os.path.join(run, "shards", sorted(os.listdir(os.path.join(run, "shards")))[index])
        with tarfile.open(path) as tar:
            member = next(m for m in tar.getmembers() if m.name.endswith(ext))
        data = bytearray(open(path, "rb").read())
        data[member.offset_data: member.offset_data + member.size] = payload(member.size)
        open(path, "wb").write(bytes(data))
        hostile[member.name.rsplit(".", 2)[0]] = ext
    stream = Stream([run], seed=0, verify=False)
    with pytest.warns(UserWarning, match="nested too deeply|not a decodable image"):
        samples = list(stream)
    assert sorted(e["key"] for e in stream.errors) == sorted(hostile) and len(samples) == 16

    def fussy(sample, rng):
        if sample["key"] == odd:
            raise RuntimeError("cannot augment this one")
        return sample

    odd = samples[5]["key"]
    picky = Stream([many_shards], seed=0, augment=fussy)
    with pytest.warns(UserWarning, match="RuntimeError: cannot augment this one"):
        kept = [s["key"] for s in picky]
    assert kept == [s["key"] for s in Stream([many_shards], seed=0) if s["key"] != odd]
    assert picky.errors == [{"shard": picky.errors[0]["shard"], "key": odd,
                             "error": "RuntimeError: cannot augment this one"}]
    with pytest.raises(RuntimeError, match="cannot augment"):
        list(Stream([many_shards], seed=0, augment=fussy, on_error="raise"))


def s3_options(env):
    return {"endpoint_url": env["FSSPEC_S3_ENDPOINT_URL"], "key": "test", "secret": "test"}


def test_a_run_on_s3_streams_like_the_local_one_fetching_each_shard_once(s3, many_shards, tmp_path):
    env, fs = s3
    fs.put(many_shards + "/", "curate-test/RUN/", recursive=True)
    block = 2 * max(shard_bytes(many_shards).values())
    local = [(s["key"], s["depth"].tobytes()) for s in Stream([many_shards], seed=3, block_bytes=block)]
    def remote(cache, cache_bytes, **kw):
        return Stream(["s3://curate-test/RUN"], seed=3, block_bytes=block, cache_dir=str(tmp_path / cache),
                      cache_bytes=cache_bytes, storage_options=s3_options(env), **kw)

    stream = remote("cache", 1 << 20)
    assert [(s["key"], s["depth"].tobytes()) for s in stream] == local
    stats = stream.io_stats()
    assert stats["fetches"] == 9 and stats.get("range_requests", 0) == 0 and stats["open_handles"] == 0
    assert stats["fetched_bytes"] == int(stream.catalogue.shard_bytes.sum())
    assert stream._reader()._presign == {0: True} and "presigned_failures" not in stats  # one signed GET each
    again = remote("cache", 1 << 20)
    assert len(list(again)) == 18 and again.io_stats().get("fetches", 0) == 0  # all from the shared cache
    small = remote("small", 70_000)  # room for two shards: the block being read, shards evicted behind it
    assert [s["key"] for s in small] == [k for k, _ in local] and small.io_stats()["fetches"] >= 4
    assert ShardCache(str(tmp_path / "small"), 70_000).usage() <= 70_000
    tiny = remote("tiny", 1000)  # no shard fits: one ranged GET per sample, never a read-ahead
    assert [s["key"] for s in tiny] == [k for k, _ in local] and tiny.io_stats()["range_requests"] == 18
    victim = sorted(fs.ls("curate-test/RUN/shards"))[4]
    fs.rm(victim)
    gone = Stream(["s3://curate-test/RUN"], seed=3, cache_dir=str(tmp_path / "gone"),
                  storage_options=s3_options(env))
    with pytest.warns(UserWarning, match="the shard is missing"):
        assert len(list(gone)) == 18 - len({e["key"] for e in gone.errors}) > 0
    assert {os.path.basename(e["shard"]) for e in gone.errors} == {os.path.basename(victim)}
    # the signed GET's 404 fell back to s3fs (which named it missing); the other shards kept their signed GETs
    assert gone.io_stats()["presigned_failures"] == 1 and gone._reader()._presign == {0: True}


def test_the_same_shards_wanted_again_fetch_the_next_once_a_fetch_has_ended(s3, many_shards, tmp_path):
    """A stream in one process names its next shards before every sample, mostly the same list; `want` returns
    at once unless something changed since, and a fetch that ended is such a change: room for the next one."""
    env, fs = s3
    fs.put(many_shards + "/", "curate-test/RUN/", recursive=True)
    catalogue = Stream(["s3://curate-test/RUN"], storage_options=s3_options(env)).catalogue
    reader = ShardReader(catalogue, max_open=3, prefetch=1, cache_dir=str(tmp_path / "cache"), cache_bytes=1 << 20,
                         storage_options=s3_options(env))
    try:
        reader.want([0, 1, 2])
        assert list(reader._pending) == [0]  # one fetch at a time
        reader._pending[0].result(timeout=60)
        reader.want([0, 1, 2])
        assert list(reader._pending) == [0, 1]
        reader._pending[1].result(timeout=60)
        reader.want([0, 1, 2])
        reader._pending[2].result(timeout=60)
        stored = [fs.cat_file(f"curate-test/RUN/shards/{catalogue.shard_names[s]}", start=0, end=512) for s in range(3)]
        assert [reader.read(s, 0, 512) for s in range(3)] == stored  # from the fetched copies
        assert reader.stats["fetches"] == 3 and reader.stats.get("range_requests", 0) == 0
    finally:
        reader.close()


def test_s3_options_that_change_a_get_are_fetched_by_s3fs_with_them(s3, many_shards, tmp_path):
    """A presigned URL carries no ``RequestPayer`` (nor SSE-C keys, nor a version): runs whose options set them
    are fetched by s3fs, which sends them."""
    env, fs = s3
    fs.put(many_shards + "/", "curate-test/RUN/", recursive=True)
    local = [s["key"] for s in Stream([many_shards], seed=4)]
    stream = Stream(["s3://curate-test/RUN"], seed=4, cache_dir=str(tmp_path / "cache"),
                    storage_options={**s3_options(env), "requester_pays": True})
    assert [s["key"] for s in stream] == local
    assert stream._reader()._presign == {0: False} and stream.io_stats()["fetches"] == 9


def test_shards_whose_samples_are_crc_checked_are_not_checksummed_again_in_transit(s3, many_shards, tmp_path):
    """botocore validates a whole GET's CRC32 in Python (a quarter to a third of a shard fetch's CPU): skipped
    where the stream checks every sample's own crc32, kept where it does not (``verify`` off, or a sample whose
    crc32 is unknown), and the user's own setting always wins."""
    env, fs = s3
    fs.put(many_shards + "/", "curate-test/RUN/", recursive=True)
    local = [s["key"] for s in Stream([many_shards], seed=1)]

    def validation(tag, unknown_crc=False, **kw):
        stream = Stream(["s3://curate-test/RUN"], seed=1, cache_dir=str(tmp_path / tag), **kw)
        if unknown_crc:
            crc32 = stream.catalogue.crc32.copy()
            crc32[5] = NO_CRC  # a row whose crc32 its run did not record: that sample goes unchecked
            stream.catalogue.crc32 = crc32
        assert [s["key"] for s in stream] == local and stream.io_stats()["fetches"] == 9
        return stream._reader()._run(0)[0].s3.meta.config.response_checksum_validation

    assert validation("checked", storage_options=s3_options(env)) == "when_required"
    assert validation("unchecked", storage_options=s3_options(env), verify=False) == "when_supported"
    assert validation("unknown", storage_options=s3_options(env), unknown_crc=True) == "when_supported"
    theirs = {**s3_options(env), "config_kwargs": {"response_checksum_validation": "when_supported"}}
    assert validation("theirs", storage_options=theirs) == "when_supported"


def test_torch_stream_with_two_dataloader_workers_reads_s3(s3, many_shards, tmp_path):
    torch = pytest.importorskip("torch")
    from sharding.torch_stream import TorchStream

    env, fs = s3
    fs.put(many_shards + "/", "curate-test/RUN/", recursive=True)

    def dataset(run, **kw):
        return TorchStream(Stream([run], batch_size=3, seed=2, augment=Augment(32, 24), **kw))

    local = list(torch.utils.data.DataLoader(dataset(many_shards), batch_size=None, num_workers=0))
    remote = dataset("s3://curate-test/RUN", cache_dir=str(tmp_path / "cache"), storage_options=s3_options(env))
    batches = list(torch.utils.data.DataLoader(remote, batch_size=None, num_workers=2))
    assert [b["batch_index"] for b in batches] == list(range(6))
    assert [b["key"] for b in batches] == [b["key"] for b in local]
    assert all(torch.equal(a["rgb"], b["rgb"]) and a["errors"] == [] for a, b in zip(batches, local, strict=True))
    assert len(os.listdir(tmp_path / "cache")) > 9  # the two workers shared one cache: 9 shards (+ lock files)


def _held_by_another_process(directory) -> set[str]:
    import fcntl

    held = set()
    for name in os.listdir(directory):
        if name.endswith(".tar"):
            fd = os.open(os.path.join(directory, name), os.O_RDONLY)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                held.add(name)
            finally:
                os.close(fd)
    return held


def test_persistent_s3_workers_hold_the_next_epochs_first_block_when_an_epoch_ends(s3, many_shards, tmp_path):
    """A StreamLoader's workers fetch the shards the next epoch opens with while this epoch ends (each worker
    the block its own first batches of epoch + 1 read), so the next epoch does not start by waiting for the
    store; another epoch set meanwhile is read just as exactly."""
    pytest.importorskip("torch")
    import time

    from sharding.shard_io import cache_name
    from sharding.torch_stream import TorchStream

    env, fs = s3
    fs.put(many_shards + "/", "curate-test/RUN/", recursive=True)
    block = 2 * max(shard_bytes(many_shards).values())

    def make(run, **kw):
        return Stream([run], batch_size=3, seed=5, augment=Augment(32, 24), block_bytes=block, max_open=4, **kw)

    def expected(epoch):
        reference = make(many_shards)
        reference.set_epoch(epoch)
        return [[s["key"] for s in batch] for _, batch in reference.batches()]

    reference = make(many_shards)
    reference.set_epoch(1)
    cat, sizes = reference.catalogue, shard_bytes(many_shards)
    opening = set()  # per worker: its batches' shards of epoch 1 in order of first use, until they make a block
    for worker in (0, 1):
        order = []
        for b in range(worker, len(reference), 2):
            order += [s for s in cat.shard[reference.rows_at(reference.positions(b))].tolist() if s not in order]
        reach = np.cumsum([sizes[cat.shard_names[s]] for s in order])
        opening |= set(order[: int(np.searchsorted(reach, block)) + 1])
    cache = tmp_path / "cache"
    dataset = TorchStream(make("s3://curate-test/RUN", cache_dir=str(cache), storage_options=s3_options(env)))
    loader = dataset.loader(num_workers=2)
    assert [b["key"] for b in loader] == expected(0)
    names = {cache_name(cat.shard_sha256[s], sizes[cat.shard_names[s]], cat.shard_url(s)): s for s in range(9)}
    deadline = time.time() + 10
    while {names[n] for n in _held_by_another_process(cache)} != opening and time.time() < deadline:
        time.sleep(0.05)  # the last of those fetches may still be landing
    assert {names[n] for n in _held_by_another_process(cache)} == opening and len(opening) < 9
    dataset.set_epoch(1)
    assert [b["key"] for b in loader] == expected(1)
    dataset.set_epoch(3)  # not the epoch the workers fetched ahead for
    assert [b["key"] for b in loader] == expected(3)


def test_cli_stream_check_names_every_damaged_sample_and_exits_1(many_shards, tmp_path):
    import json

    clean = run_cli("stream", many_shards, "--check")
    assert clean.returncode == 0 and "18 samples checked (decoded, crc32): 18 intact, 0 damaged" in clean.stdout
    run = str(tmp_path / "RUN")
    shutil.copytree(many_shards, run)
    flipped = {flip_member(run, "rgb.jpg", 0), flip_member(run, "depth.exr", 5), flip_member(run, "meta.json", 11)}
    shards = sorted(os.listdir(os.path.join(run, "shards")))
    truncated, deleted = shards[3], shards[6]
    with open(os.path.join(run, "shards", truncated), "r+b") as f:
        f.truncate(1024)
    os.remove(os.path.join(run, "shards", deleted))
    rows = [r for r in read_manifests(run).to_pylist() if r["status"] == "kept"]
    lost = {(r["key"], r["shard"]) for r in rows if r["shard"] in (truncated, deleted)}
    result = run_cli("stream", run, "--check", "--json")
    assert result.returncode == 1, result.stderr
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    named = {(d["damaged"], os.path.basename(d["shard"])) for d in lines[:-1]}
    assert named == flipped | lost and lines[-1]["damaged"] == len(named) and lines[-1]["samples"] == 18 - len(named)
    listing = run_cli("stream", run, "--count", "18")  # no decoding, but no missing bytes listed as fine either
    assert listing.returncode == 1
    listed = {line.split()[1] for line in listing.stdout.splitlines() if line.strip()[:1].isdigit()}
    assert not listed & {k for k, _ in lost} and {k for k, _ in lost} <= {
        line.split()[1] for line in listing.stdout.splitlines() if line.startswith("DAMAGED")}
