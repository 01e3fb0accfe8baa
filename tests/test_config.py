"""EnvConfig: six groups of plain data, one way to change them, and the configs of 0.1."""

import dataclasses

import pytest

from formation.config import GROUPS, REMOVED_OPTIONS, EnvConfig, World


def test_groups_are_plain_frozen_data_without_torch():
    cfg = EnvConfig()
    for name, cls in GROUPS.items():
        group = getattr(cfg, name)
        assert isinstance(group, cls) and dataclasses.is_dataclass(group)
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(group, dataclasses.fields(group)[0].name, 0)
    import formation.config as module

    assert "torch" not in vars(module)


def test_field_names_are_unique_across_groups():
    names = [f.name for cls in GROUPS.values() for f in dataclasses.fields(cls)]
    assert len(names) == len(set(names))


def test_three_spellings_of_a_change_agree():
    a = EnvConfig().replace(max_steps=200)
    b = EnvConfig().replace(world={"max_steps": 200})
    c = EnvConfig().replace(**{"world.max_steps": 200})
    d = EnvConfig(world=World(max_steps=200))
    assert a == b == c == d and a.world.max_steps == 200
    assert a.replace(dt=1).world.dt == 1.0 and isinstance(a.replace(dt=1).world.dt, float)


def test_to_dict_round_trips_through_from_dict():
    cfg = EnvConfig().replace(slot_error_scale=2.0, start_jitter=0.5, target=(100, 50))
    data = cfg.to_dict()
    assert set(data) == set(GROUPS) and data["world"]["target"] == [100.0, 50.0]
    assert EnvConfig.from_dict(data) == cfg


@pytest.mark.parametrize(
    ("changes", "error", "match"),
    [
        ({"max_stepz": 3}, TypeError, "unknown EnvConfig key 'max_stepz'"),
        ({"world.dtt": 3}, TypeError, r"unknown EnvConfig key world\.dtt"),
        ({"wrld.dt": 3}, TypeError, "unknown EnvConfig group 'wrld'"),
        ({"world": 3}, TypeError, "EnvConfig.world must be a mapping"),
        ({"max_steps": 2.5}, TypeError, "EnvConfig.world.max_steps must be an integer"),
        ({"dt": "fast"}, TypeError, "EnvConfig.world.dt must be a number"),
        ({"dt": float("nan")}, ValueError, "EnvConfig.world.dt must be finite"),
        ({"leader_sees_turn_rate": 1}, TypeError, "must be true or false"),
        ({"dt": -1.0}, ValueError, r"EnvConfig\.world: dt must be > 0"),
        ({"target": (1.0,)}, TypeError, r"EnvConfig\.world\.target must be a finite pair"),
        ({"min_obstacles": 9}, ValueError, "min_obstacles <= max_obstacles"),
        ({"max_steps": 3, "world.max_steps": 4}, TypeError, "given twice"),
    ],
)
def test_bad_values_are_named(changes, error, match):
    with pytest.raises(error, match=match):
        EnvConfig().replace(**changes)


def test_removed_options_load_when_off_and_are_refused_when_on():
    flat_01 = {"max_steps": 300, "follower_sees_walls": False, "leader_slot_accel": 0.0}
    assert EnvConfig.from_dict(flat_01).world.max_steps == 300
    with pytest.raises(ValueError, match="'follower_sees_walls' .* was removed"):
        EnvConfig.from_dict({"follower_sees_walls": True})
    for name, off in REMOVED_OPTIONS.items():
        assert EnvConfig().replace(**{name: off}) == EnvConfig()


def test_evaluation_turns_only_the_randomization_off():
    cfg = EnvConfig().replace(start_jitter=0.5, follower_only_obstacles=8, slot_error_scale=2.0)
    plain = cfg.evaluation()
    assert plain.randomization == EnvConfig().randomization
    assert plain.sensing == cfg.sensing and not plain.randomization.draws_formations
    assert cfg.randomization.draws_formations
