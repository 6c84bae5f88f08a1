import pytest

from curate.config import ConfigError, resolve


def test_precedence_defaults_then_source_file_then_config_file_then_set(tmp_path):
    cfg = resolve("synthetic", "out")
    assert cfg.values["synthetic.scenes"] == 32  # configs/synthetic.toml over the adapter's default (48)
    assert cfg.values["shard.depth_precision"] == "half"
    file = tmp_path / "mine.toml"
    file.write_text('[synthetic]\nscenes = 5\nseed = 9\n[shard]\ndepth_precision = "float32"\n')
    cfg = resolve("synthetic", "out", config_file=str(file), sets=["synthetic.seed=11"])
    assert (cfg.values["synthetic.scenes"], cfg.values["synthetic.seed"]) == (5, 11)
    assert cfg.values["shard.depth_precision"] == "float32"


def test_set_parses_lists_bools_and_numbers():
    cfg = resolve("synthetic", "out", sets=["synthetic.resolutions=64x48, 32x24", "synthetic.hfov_range=20,40",
                                            "source.metric=false", "shard.max_bytes=1000"])
    assert cfg.values["synthetic.resolutions"] == ["64x48", "32x24"]
    assert cfg.values["synthetic.hfov_range"] == [20.0, 40.0]
    assert cfg.values["source.metric"] is False and cfg.values["shard.max_bytes"] == 1000


@pytest.mark.parametrize("sets, words", [
    (["nope=1"], "unknown key 'nope'"),
    (["synthetic.sed=1"], "Did you mean synthetic.seed"),
    (["shard.rgb_format=webp"], "choose from jpg, png"),
    (["shard.max_bytes=0"], "must be positive"),
    (["source.metric=maybe"], "expected bool"),
    (["synthetic.seed"], "expected key=value"),
    (["shard.depth_zip_level=13"], "shard.depth_zip_level must be in 1…12"),
])
def test_bad_keys_and_values_name_the_key_and_what_is_allowed(sets, words):
    with pytest.raises(ConfigError, match=words):
        resolve("synthetic", "out", sets=sets)


def test_bad_config_file_key_names_the_file(tmp_path):
    file = tmp_path / "bad.toml"
    file.write_text("[shard]\nquality = 3\n")
    with pytest.raises(ConfigError, match=r"bad.toml: unknown key 'shard.quality'"):
        resolve("synthetic", "out", config_file=str(file))


def test_hash_ignores_workers_and_out_but_not_outputs():
    a = resolve("synthetic", "a", workers=1)
    assert a.hash() == resolve("synthetic", "b", workers=3, strict=True).hash()
    assert a.hash() != resolve("synthetic", "a", sets=["synthetic.seed=1"]).hash()
    assert a.hash() != resolve("synthetic", "a", limit=5).hash()
