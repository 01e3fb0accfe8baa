"""formation.checkpoint: atomic saves, and one clear error for every file that cannot load."""

import os

import pytest
import torch

from formation import EnvConfig, FormationEnv
from formation.checkpoint import CHECKPOINT_FORMAT, CheckpointError, load_checkpoint, save_atomic
from formation.models import checkpoint_env_config, load_policy


class _Payload:
    """Pickled as a call of ``os.system``: what a malicious checkpoint would hold."""

    def __reduce__(self):
        return (os.system, ("echo this must never run",))


def _error(path) -> str:
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    assert isinstance(err.value, ValueError)
    message = str(err.value)
    assert str(path) in message  # names the file
    return message


def test_a_checkpoint_saves_atomically_and_loads(tiny_checkpoint, tmp_path):
    path = tiny_checkpoint()
    ckpt = load_checkpoint(path)
    assert ckpt["format"] == CHECKPOINT_FORMAT and set(ckpt["actors"]) == {"leader", "followers"}
    save_atomic({**ckpt, "extra": torch.ones(2)}, path)  # over the old file
    assert torch.equal(load_checkpoint(path)["extra"], torch.ones(2))
    assert [p.name for p in tmp_path.iterdir()] == ["tiny.pt"]  # no temporary file left


def test_an_interrupted_save_leaves_the_old_file_and_no_temporary(tiny_checkpoint, tmp_path):
    path = tiny_checkpoint()
    before = path.read_bytes()

    class Unsaveable:
        def __reduce__(self):
            raise KeyboardInterrupt  # an interruption in the middle of torch.save

    with pytest.raises(KeyboardInterrupt):
        save_atomic({"x": Unsaveable()}, path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["tiny.pt"]


def test_missing_file(tmp_path):
    assert "no such file" in _error(tmp_path / "none.pt")
    assert "not a file" in _error(tmp_path)


def test_empty_file(tmp_path):
    path = tmp_path / "empty.pt"
    path.write_bytes(b"")
    assert "empty" in _error(path)


@pytest.mark.parametrize("keep", [0.5, 0.99])
def test_truncated_file(tiny_checkpoint, keep):
    path = tiny_checkpoint()
    data = path.read_bytes()
    path.write_bytes(data[: int(keep * len(data))])
    assert "truncated or corrupt" in _error(path)


def test_corrupt_file(tiny_checkpoint):
    path = tiny_checkpoint()
    data = bytearray(path.read_bytes())
    data[100:160] = b"x" * 60  # inside the pickled data: the zip's directory still reads
    path.write_bytes(bytes(data))
    assert "corrupt" in _error(path)


def test_not_a_torch_file(tmp_path):
    path = tmp_path / "notes.pt"
    path.write_text("not a checkpoint\n" * 10)
    assert "truncated or corrupt, or not a torch file" in _error(path)


@pytest.mark.parametrize("obj", [torch.zeros(3), {"actors": {}, "network": {}}, [1, 2]])
def test_a_torch_file_that_is_not_a_checkpoint_of_this_project(tmp_path, obj):
    path = tmp_path / "other.pt"
    torch.save(obj, path)
    assert "not a checkpoint of formation (no 'format' entry" in _error(path)
    torch.save({"format": "someone-else/1", "actors": {}}, path)
    assert "format 'someone-else/1' is not a checkpoint of formation" in _error(path)


def test_another_format_version(tiny_checkpoint):
    message = _error(tiny_checkpoint("old.pt", fmt="formation-ddpg/1"))
    assert "checkpoint format 'formation-ddpg/1'" in message and "retrain" in message


def test_an_incomplete_checkpoint(tmp_path):
    path = tmp_path / "part.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "actors": {}}, path)
    assert "incomplete, no 'network'" in _error(path)


def test_pickled_objects_are_refused_without_running_them(tmp_path, capfd):
    path = tmp_path / "evil.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "actors": {}, "network": {}, "x": _Payload()}, path)
    message = _error(path)
    assert "pickled Python objects" in message and "system" in message
    assert "must never run" not in capfd.readouterr().out


def test_a_flat_env_config_of_formation_0_1_still_loads(tiny_checkpoint, tmp_path):
    """Checkpoints written before the grouped config hold a flat ``env_config``."""
    ckpt = load_checkpoint(tiny_checkpoint())
    flat = {k: v for group in EnvConfig().to_dict().values() for k, v in group.items()}
    flat.update(max_steps=77, follower_sees_walls=False)  # a removed option, off
    path = save_atomic({**ckpt, "env_config": flat}, tmp_path / "old.pt")
    assert checkpoint_env_config(path).world.max_steps == 77
    flat["follower_sees_walls"] = True  # a removed option that was on: refused, named
    path = save_atomic({**ckpt, "env_config": flat}, tmp_path / "walls.pt")
    with pytest.raises(CheckpointError, match="follower_sees_walls"):
        checkpoint_env_config(path)


def test_load_policy_raises_the_same_error(tmp_path):
    path = tmp_path / "none.pt"
    with pytest.raises(CheckpointError, match="no such file"):
        load_policy(path, FormationEnv("paper-3"))


def test_a_save_removes_the_temporary_file_a_killed_writer_left(tiny_checkpoint, tmp_path):
    path = tiny_checkpoint("run.pt")
    stale = tmp_path / ".run.pt.abc123.tmp"  # what a SIGKILL during torch.save leaves
    stale.write_bytes(b"half a checkpoint")
    save_atomic(load_checkpoint(path), path)
    assert not stale.exists() and load_checkpoint(path)["format"] == CHECKPOINT_FORMAT
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.pt"]
