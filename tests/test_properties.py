"""Property-based tests of the public surface (Hypothesis).

Every invalid input raises a ``ValueError`` or ``TypeError`` (``FormationError`` is a
``ValueError``) whose message names the offending key or value; every valid one builds an env
whose observations and rewards are finite and within the declared bounds; the same seed gives
the same rollout. The number of examples per property is fixed (``FORMATION_EXAMPLES``, 25 by
default) and the examples are derandomised, so that a run is deterministic.
"""

from __future__ import annotations

import json
import math
import os

import pytest
import torch
import yaml
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from formation import EnvConfig, FormationEnv
from formation.config import GROUPS
from formation.sim.features import raw_bounds
from formation.tree import Formation, FormationError

EXAMPLES = int(os.environ.get("FORMATION_EXAMPLES", "25"))
PROFILE = settings(
    max_examples=EXAMPLES,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

# ---------------------------------------------------------------- formations


@st.composite
def trees(draw, max_followers: int = 6) -> dict:
    """A valid formation document: each follower's parent comes before it."""
    n = draw(st.integers(1, max_followers))
    names = [f"v{i}" for i in range(n)]
    followers = []
    for i, name in enumerate(names):
        parent = draw(st.sampled_from(["leader", *names[:i]]))
        followers.append(
            {
                "name": name,
                "parent": parent,
                "distance": draw(st.floats(8.0, 30.0)),
                "bearing": draw(st.floats(-math.pi, math.pi)),
            }
        )
    return {"followers": followers, "min_separation": 0.0}


def seeded_rollout(env: FormationEnv, steps: int) -> list:
    """``steps`` steps with actions in [-1, 1] from a generator of the test's own."""
    gen = torch.Generator().manual_seed(0)
    td, out = env.reset(), []
    for _ in range(steps):
        for group, width in (("leader", 1), ("followers", 2)):
            shape = (*td[group, "observation"].shape[:-1], width)
            td[group, "action"] = torch.rand(shape, generator=gen) * 2 - 1
        td = env.step(td)
        out.append(td["next"].clone())
        td = env.step_mdp(td)
    return out


def assert_finite_and_bounded(env: FormationEnv, steps: list) -> None:
    for group in ("leader", "followers"):
        low, high = (torch.tensor(b) for b in raw_bounds(env, group))
        for nxt in steps:
            obs, reward = nxt[group, "observation"], nxt[group, "reward"]
            assert torch.isfinite(obs).all() and torch.isfinite(reward).all()
            assert (obs >= low - 1e-4).all() and (obs <= high + 1e-4).all()


@PROFILE
@given(trees())
def test_valid_trees_give_finite_bounded_rollouts_and_repeat_with_the_seed(doc):
    tree = Formation.from_dict(doc)  # min_separation 0: every generated tree is valid
    assert Formation.from_dict(tree.to_dict()) == tree
    runs = [seeded_rollout(FormationEnv(tree, num_envs=2, seed=3), 5) for _ in range(2)]
    assert_finite_and_bounded(FormationEnv(tree, num_envs=2, seed=3), runs[0])
    for a, b in zip(*runs, strict=True):
        assert (a == b).all()


MUTATIONS = {
    "unknown parent": (lambda d: d["followers"][-1].update(parent="ghost"), "ghost"),
    "duplicate name": (lambda d: d["followers"].append(dict(d["followers"][0])), "v0"),
    "zero distance": (lambda d: d["followers"][0].update(distance=0.0), "v0"),
    "negative distance": (lambda d: d["followers"][0].update(distance=-3.0), "v0"),
    "nan distance": (lambda d: d["followers"][0].update(distance=float("nan")), "v0"),
    "inf distance": (lambda d: d["followers"][0].update(distance=float("inf")), "v0"),
    "text distance": (lambda d: d["followers"][0].update(distance="far"), "distance"),
    "nan bearing": (lambda d: d["followers"][0].update(bearing=float("nan")), "v0"),
    "two bearings": (lambda d: d["followers"][0].update(type="left"), "exactly one"),
    "unknown key": (lambda d: d["followers"][0].update(colour="red"), "colour"),
    "missing parent": (lambda d: d["followers"][0].pop("parent"), "parent"),
    "unknown top key": (lambda d: d.update(vehicles=3), "vehicles"),
    "leader's name": (lambda d: d["followers"][0].update(name="leader"), "leader"),
    "cycle": (
        lambda d: d["followers"].extend(
            [
                {"name": "c1", "parent": "c2", "distance": 9.0, "bearing": 0.0},
                {"name": "c2", "parent": "c1", "distance": 9.0, "bearing": 1.0},
            ]
        ),
        "cycle",
    ),
}


@PROFILE
@given(trees(), st.sampled_from(sorted(MUTATIONS)))
def test_invalid_trees_raise_a_formation_error_naming_the_problem(doc, kind):
    mutate, named = MUTATIONS[kind]
    mutate(doc)
    with pytest.raises(FormationError, match=named):
        Formation.from_dict(doc)


@PROFILE
@given(trees(), st.sampled_from([".yaml", ".json"]))
def test_formation_documents_round_trip_through_files(tmp_path_factory, doc, suffix):
    tree = Formation.from_dict(doc)
    path = tmp_path_factory.mktemp("f") / f"tree{suffix}"
    dump = json.dumps if suffix == ".json" else yaml.safe_dump
    path.write_text(dump(tree.to_dict()))
    assert Formation.from_file(path) == tree
    path.write_text(path.read_text()[: len(path.read_text()) // 2] + "{[")
    with pytest.raises(FormationError, match=str(path.name)):
        Formation.from_file(path)


# ---------------------------------------------------------------- configs

FIELDS = [
    (g, f.name, f.type) for g, cls in GROUPS.items() for f in cls.__dataclass_fields__.values()
]


@PROFILE
@given(
    st.sampled_from(FIELDS),
    st.one_of(st.text(max_size=4), st.lists(st.integers(), max_size=1), st.none()),
)
def test_a_wrongly_typed_config_value_names_its_key(field, value):
    group, name, kind = field
    if kind.startswith("tuple"):
        value = [value]
    with pytest.raises(TypeError, match=name):
        EnvConfig().replace(**{f"{group}.{name}": value})


@PROFILE
@given(st.text(min_size=1, max_size=12).filter(lambda k: k not in {f for _, f, _ in FIELDS}))
def test_an_unknown_config_key_is_named(key):
    from formation.config import REMOVED_OPTIONS

    if key in GROUPS or key in REMOVED_OPTIONS:
        return
    with pytest.raises(TypeError, match="unknown EnvConfig"):
        EnvConfig().replace(**{key: 1})


@PROFILE
@given(
    st.floats(0.05, 2.0),
    st.integers(1, 50),
    st.floats(20.0, 200.0),
    st.integers(0, 8),
    st.booleans(),
    st.floats(0.0, 3.0),
)
def test_valid_configs_give_finite_bounded_observations(dt, steps, rng, k, sees, scale):
    cfg = EnvConfig().replace(
        dt=dt,
        max_steps=steps,
        sensing_range=rng,
        min_obstacles=min(k, 4),
        max_obstacles=max(k, 4),
        leader_sees_turn_rate=sees,
        follower_sees_turn_rate=sees,
        slot_error_scale=scale,
    )
    env = FormationEnv("paper-5", num_envs=3, config=cfg, seed=1)
    assert_finite_and_bounded(env, seeded_rollout(env, 5))


# ---------------------------------------------------------------- obstacle lists


VALID_DISC = st.tuples(
    st.floats(-240.0, 240.0), st.floats(-240.0, 240.0), st.floats(0.5, 30.0)
).map(list)
JUNK_DISC = st.lists(
    st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=2)), max_size=4
)


@PROFILE
@given(
    st.one_of(
        st.lists(VALID_DISC, min_size=1, max_size=4),  # half the cases: valid layouts
        st.lists(st.one_of(VALID_DISC, JUNK_DISC), min_size=1, max_size=4),
    )
)
def test_obstacle_lists_are_valid_or_refused_with_a_named_problem(discs):
    valid = all(
        len(d) == 3 and all(isinstance(v, float) and math.isfinite(v) for v in d) and d[2] > 0
        for d in discs
    )
    event("valid layout" if valid else "refused layout")
    if valid:
        env = FormationEnv("paper-3", num_envs=1, obstacles=discs, seed=0)
        assert torch.isfinite(env.rollout(3)["next", "followers", "observation"]).all()
        return
    with pytest.raises(ValueError, match="obstacle"):
        FormationEnv("paper-3", num_envs=1, obstacles=discs, seed=0)


# ---------------------------------------------------------------- actions

ENV = FormationEnv("paper-3", num_envs=2, obstacles=[], seed=0)


@PROFILE
@given(st.lists(st.floats(-1e6, 1e6), min_size=6, max_size=6))
def test_finite_actions_of_any_size_give_finite_observations(values):
    td = ENV.reset()
    a = torch.tensor(values, dtype=torch.float32)
    td["leader", "action"] = a[:2].view(2, 1, 1)
    td["followers", "action"] = a.repeat(2)[:8].view(2, 2, 2)
    nxt = ENV.step(td)["next"]
    assert torch.isfinite(nxt["followers", "observation"]).all()
    assert torch.isfinite(nxt["followers", "reward"]).all()


@PROFILE
@given(
    st.sampled_from(["nan", "inf", "shape", "dtype", "missing"]),
    st.sampled_from(["leader", "followers"]),
)
def test_bad_actions_are_refused_naming_the_group(kind, group):
    td = ENV.reset()
    td["leader", "action"] = torch.zeros(2, 1, 1)
    td["followers", "action"] = torch.zeros(2, 2, 2)
    good = td[group, "action"]
    if kind == "nan":
        td[group, "action"] = torch.full_like(good, float("nan"))
    elif kind == "inf":
        td[group, "action"] = torch.full_like(good, float("inf"))
    elif kind == "shape":
        td[group] = td[group].exclude("action")
        td.set((group, "action"), torch.zeros(2, good.shape[1], 3), inplace=False)
    elif kind == "dtype":
        td[group, "action"] = good.to(torch.int64)
    else:
        td[group] = td[group].exclude("action")
    error = TypeError if kind == "dtype" else ValueError
    with pytest.raises(error, match=group):
        ENV.step(td)
