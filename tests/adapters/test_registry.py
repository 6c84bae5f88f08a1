"""Every registered adapter honours the contract, and its configs/<name>.toml states the facts."""

import pytest

import adapters
from curate.config import resolve, source_defaults_file


@pytest.mark.parametrize("name", sorted(adapters.SOURCES))
def test_adapter_contract_and_config_facts(name):
    module = adapters.get(name)
    assert module.NAME == name and callable(module.list_units) and callable(module.read_unit)
    assert isinstance(module.OPTIONS, dict) and module.__doc__ and len(module.__doc__) > 200
    facts = source_defaults_file(name)
    assert facts["source.label_type"] in ("synthetic", "sfm", "lidar") and isinstance(facts["source.metric"], bool)
    low, high = facts["filters.depth_range.range"]
    assert 0 <= low < high
    resolve(name, "out")  # the config resolves with the source's own file


def test_unknown_source_lists_every_registered_one():
    with pytest.raises(adapters.UnknownSourceError) as info:
        adapters.get("wayymo")
    for name in adapters.SOURCES:
        assert name in str(info.value)
