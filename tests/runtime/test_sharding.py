"""--shard I/N and torchrun's RANK/WORLD_SIZE/LOCAL_RANK."""

import pytest

from crfstereo.errors import InputError
from crfstereo.runtime.sharding import Shard, parse_shard, resolve_shard, shard_from_environment


@pytest.mark.parametrize(
    ("text", "expected"), [("0/1", Shard(0, 1)), ("1/2", Shard(1, 2)), (" 3 / 4", Shard(3, 4))]
)
def test_parse_shard(text, expected):
    assert parse_shard(text) == expected


@pytest.mark.parametrize("text", ["3/2", "2/2", "-1/2", "0/0", "1", "a/b", "1/2/3"])
def test_parse_shard_rejects_impossible_shards(text):
    with pytest.raises(InputError, match="expected .*shard I/N"):
        parse_shard(text)


def test_torchrun_environment_gives_the_shard_and_local_rank():
    environment = {"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1", "MASTER_PORT": "29500"}
    assert shard_from_environment(environment) == (Shard(3, 4), 1)
    assert shard_from_environment({}) == (None, None)
    assert shard_from_environment({"RANK": "0", "WORLD_SIZE": "1"}) == (Shard(0, 1), None)
    assert resolve_shard(None, environment) == (Shard(3, 4), 1)
    assert resolve_shard(None, {}) == (Shard(0, 1), None)
    assert resolve_shard(Shard(1, 2), {})[0] == Shard(1, 2)
    assert resolve_shard(Shard(3, 4), environment)[0] == Shard(3, 4)  # agreeing is fine


@pytest.mark.parametrize(
    ("environment", "message"),
    [
        ({"RANK": "4", "WORLD_SIZE": "4"}, "0 <= RANK < WORLD_SIZE"),
        ({"RANK": "x", "WORLD_SIZE": "4"}, "integer RANK"),
        ({"WORLD_SIZE": "2"}, "integer RANK"),
        ({"RANK": "0", "WORLD_SIZE": "2", "LOCAL_RANK": "gpu0"}, "LOCAL_RANK"),
    ],
)
def test_bad_torchrun_environment(environment, message):
    with pytest.raises(InputError, match=message):
        shard_from_environment(environment)


def test_shard_option_that_contradicts_torchrun_is_refused():
    with pytest.raises(InputError, match="disagrees with torchrun"):
        resolve_shard(Shard(0, 2), {"RANK": "1", "WORLD_SIZE": "4"})
