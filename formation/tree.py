"""The formation tree: who follows whom, and where (docs/task.md, *Formation*).

A :class:`Formation` is a tree rooted at the leader. Every follower ``j`` has a parent
``P(j)`` (the leader or another follower) and a slot in the parent's body frame at distance
``d_j`` (m) and bearing ``beta_j`` (rad, measured from the parent's heading, positive to the
left). Its desired position is ``p*_j = p_P + d_j (cos(psi_P + beta_j), sin(psi_P + beta_j))``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
import yaml

__all__ = [
    "Follower",
    "Formation",
    "FormationError",
    "LEFT",
    "RIGHT",
    "PRESETS",
    "subtree_radius",
]

LEFT = 3 * math.pi / 4
"""The paper's "Left" follower: behind the parent, 45 degrees off its backward axis, to the left."""
RIGHT = -3 * math.pi / 4
"""The paper's "Right" follower, mirrored."""

_BEARINGS = {"left": LEFT, "right": RIGHT}


class FormationError(ValueError):
    """A formation that cannot be simulated: the message names the offending vehicle."""


@dataclass(frozen=True)
class Follower:
    """One follower's slot.

    Attributes:
        name: unique vehicle name.
        parent: name of the vehicle whose slot frame this follower uses (the leader or a follower).
        distance: slot distance ``d_j`` from the parent, m.
        bearing: slot bearing ``beta_j`` from the parent's heading, rad (``LEFT``/``RIGHT`` for the
            paper's types).
    """

    name: str
    parent: str
    distance: float
    bearing: float


class Formation:
    """A validated leader–follower tree.

    Followers keep the order they are given in: it is their order in the env's ``followers``
    group.

    Args:
        followers: the followers' slots.
        leader: the leader's name.
        min_separation: smallest allowed distance between two nominal slots (the leader
            included), m.

    Raises:
        FormationError: two vehicles with one name, an unknown parent, a cycle, a distance
            ``<= 0`` or not finite, or two nominal slots closer than ``min_separation``.

    Example:
        >>> f = Formation([Follower("f1", "leader", 20.0, LEFT),
        ...                Follower("f2", "leader", 20.0, RIGHT)])
        >>> f.num_vehicles
        3
        >>> [round(v, 2) for v in f.nominal_offsets()[1].tolist()]
        [-14.14, -14.14]
    """

    def __init__(
        self,
        followers: Sequence[Follower],
        leader: str = "leader",
        min_separation: float = 5.0,
    ) -> None:
        self.leader = str(leader)
        self.followers: tuple[Follower, ...] = tuple(followers)
        self.min_separation = float(min_separation)
        self._validate()
        names = self.names
        self.parent_index = torch.tensor(
            [names.index(f.parent) for f in self.followers], dtype=torch.long
        )
        self.distances = torch.tensor([f.distance for f in self.followers], dtype=torch.float32)
        self.bearings = torch.tensor([f.bearing for f in self.followers], dtype=torch.float32)
        self.levels = torch.tensor([self._level(f.name) for f in self.followers], dtype=torch.long)

    # ------------------------------------------------------------------ construction
    @classmethod
    def preset(cls, name: str) -> Formation:
        """One of the named formations: ``paper-3``, ``paper-5``, ``paper-9`` (docs/task.md,
        *Formation*) or ``recursive-27``, ``recursive-81`` (:meth:`recursive`)."""
        if name not in PRESETS:
            raise FormationError(
                f"unknown formation preset {name!r}; known presets: {', '.join(sorted(PRESETS))}"
            )
        return PRESETS[name]()

    @classmethod
    def recursive(cls, depth: int, distance: float = 20.0) -> Formation:
        """The paper's recursive pattern: ``3**depth`` vehicles.

        Depth 1 is the basic formation (a leader with a Left and a Right follower at
        ``distance``). Depth ``k`` is the depth ``k-1`` formation plus two copies of it, whose
        leaders follow the leader as Left and Right at ``distance * 2**(k-1)``. Depth 2 is exactly
        ``paper-9``, in its order; depth 3 has 27 vehicles, depth 4 has 81. Followers are named
        ``f1``, ``f2``, ... in group order.
        """
        if int(depth) != depth or depth < 1:
            raise FormationError(
                f"recursive formation depth must be an integer >= 1, got {depth!r}"
            )
        if not distance > 0:
            raise FormationError(f"recursive formation distance must be > 0, got {distance!r}")
        raw = _recursive_followers("leader", int(depth), float(distance))
        rename = {f.name: f"f{i + 1}" for i, f in enumerate(raw)} | {"leader": "leader"}
        return cls([Follower(rename[f.name], rename[f.parent], f.distance, f.bearing) for f in raw])

    @classmethod
    def from_dict(cls, data: Mapping) -> Formation:
        """Builds a formation from a mapping, the content of a YAML/JSON formation file.

        Format::

            leader: leader            # optional, default "leader"
            min_separation: 5.0       # optional, m
            followers:
              - {name: f1, parent: leader, distance: 20, type: left}
              - {name: f2, parent: leader, distance: 20, bearing: -2.356}   # rad
              - {name: f3, parent: f1, distance: 20, bearing_deg: 180}
        """
        if not isinstance(data, Mapping):
            raise FormationError(f"a formation must be a mapping, got {type(data).__name__}")
        unknown = set(data) - {"leader", "followers", "min_separation"}
        if unknown:
            raise FormationError(
                f"unknown formation key(s) {sorted(unknown)}; "
                "expected 'leader', 'followers', 'min_separation'"
            )
        raw = data.get("followers")
        if not isinstance(raw, list) or not raw:
            raise FormationError("a formation needs a non-empty list 'followers'")
        return cls(
            [_follower_from_dict(i, entry) for i, entry in enumerate(raw)],
            leader=data.get("leader", "leader"),
            min_separation=data.get("min_separation", 5.0),
        )

    @classmethod
    def from_file(cls, path: str | Path) -> Formation:
        """Loads a formation from a ``.yaml``/``.yml`` or ``.json`` file (see :meth:`from_dict`)."""
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix not in (".yaml", ".yml", ".json"):
            raise FormationError(f"{path}: a formation file must end in .yaml, .yml or .json")
        text = path.read_text()
        try:
            data = json.loads(text) if suffix == ".json" else yaml.safe_load(text)
        except (yaml.YAMLError, json.JSONDecodeError) as err:
            kind = "JSON" if suffix == ".json" else "YAML"
            raise FormationError(f"{path}: not valid {kind}: {err}") from None
        try:
            return cls.from_dict(data)
        except FormationError as err:
            raise FormationError(f"{path}: {err}") from None

    def to_dict(self) -> dict:
        """The inverse of :meth:`from_dict` (bearings in rad)."""
        return {
            "leader": self.leader,
            "min_separation": self.min_separation,
            "followers": [
                {"name": f.name, "parent": f.parent, "distance": f.distance, "bearing": f.bearing}
                for f in self.followers
            ],
        }

    # ------------------------------------------------------------------ properties
    @property
    def names(self) -> list[str]:
        """Vehicle names, the leader first, then the followers in order."""
        return [self.leader] + [f.name for f in self.followers]

    @property
    def num_vehicles(self) -> int:
        return 1 + len(self.followers)

    @property
    def num_followers(self) -> int:
        return len(self.followers)

    @property
    def depth(self) -> int:
        """The deepest follower's level (1 for followers of the leader)."""
        return int(self.levels.max())

    def nominal_offsets(self) -> torch.Tensor:
        """Every vehicle's position in the leader's frame when every parent sits in its slot.

        Returns:
            ``(num_vehicles, 2)`` in a frame whose origin is the leader and whose heading is
            north (pi/2): x east, y north, m. Row 0 (the leader) is zero.
        """
        offsets = torch.zeros(self.num_vehicles, 2, dtype=torch.float64)
        heading = math.pi / 2
        for j in self._topological_order():
            f = self.followers[j]
            p = int(self.parent_index[j])
            offsets[j + 1, 0] = offsets[p, 0] + f.distance * math.cos(heading + f.bearing)
            offsets[j + 1, 1] = offsets[p, 1] + f.distance * math.sin(heading + f.bearing)
        return offsets.to(torch.float32)

    def half_width(self) -> float:
        """Largest lateral distance of a nominal slot from the leader's track, m."""
        return float(self.nominal_offsets()[:, 0].abs().max())

    def radius(self) -> float:
        """Largest distance of a nominal slot from the leader, m."""
        return float(self.nominal_offsets().norm(dim=-1).max())

    def slots(self, position: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
        """Desired follower positions from every vehicle's *actual* pose.

        Args:
            position: ``(*batch, num_vehicles, 2)`` world frame, m (leader first).
            heading: ``(*batch, num_vehicles)`` rad.

        Returns:
            ``(*batch, num_followers, 2)`` world frame, m.
        """
        idx = self.parent_index.to(position.device)
        angle = heading[..., idx] + self.bearings.to(position.device)
        d = self.distances.to(position.device)
        direction = torch.stack((torch.cos(angle), torch.sin(angle)), dim=-1)
        return position[..., idx, :] + d.unsqueeze(-1) * direction

    def __len__(self) -> int:
        return self.num_vehicles

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Formation) and self.to_dict() == other.to_dict()

    def __repr__(self) -> str:
        return f"Formation({self.num_vehicles} vehicles, depth {self.depth})"

    # ------------------------------------------------------------------ validation
    def _validate(self) -> None:
        if not self.followers:
            raise FormationError("a formation needs at least one follower")
        seen = {self.leader}
        for f in self.followers:
            if not isinstance(f, Follower):
                raise FormationError(f"followers must be Follower objects, got {f!r}")
            if f.name in seen:
                if f.name == self.leader:
                    raise FormationError(
                        f"follower {f.name!r} has the leader's name: a formation has exactly one "
                        "leader"
                    )
                raise FormationError(f"two vehicles are named {f.name!r}")
            seen.add(f.name)
        for f in self.followers:
            if f.parent not in seen:
                raise FormationError(f"follower {f.name!r}: unknown parent {f.parent!r}")
            if f.parent == f.name:
                raise FormationError(f"follower {f.name!r} is its own parent (a cycle)")
            if not (math.isfinite(f.distance) and f.distance > 0):
                raise FormationError(
                    f"follower {f.name!r}: slot distance must be > 0 m, got {f.distance!r}"
                )
            if not math.isfinite(f.bearing):
                raise FormationError(f"follower {f.name!r}: bearing must be finite")
        parent = {f.name: f.parent for f in self.followers}
        for f in self.followers:
            path, node = [f.name], f.parent
            while node != self.leader:
                if node in path:
                    cycle = " -> ".join(path[path.index(node) :] + [node])
                    raise FormationError(
                        f"follower {node!r} is in a cycle ({cycle}): it never reaches the leader"
                    )
                path.append(node)
                node = parent[node]
        self.parent_index = torch.tensor(
            [self.names.index(f.parent) for f in self.followers], dtype=torch.long
        )
        offsets = self.nominal_offsets().to(torch.float64)
        gap = torch.cdist(offsets, offsets)
        gap.fill_diagonal_(float("inf"))
        i, j = divmod(int(torch.argmin(gap)), self.num_vehicles)
        if float(gap[i, j]) < self.min_separation:
            a, b = sorted((i, j))
            raise FormationError(
                f"slots of {self.names[a]!r} and {self.names[b]!r} overlap: "
                f"{float(gap[i, j]):.2f} m apart, less than min_separation={self.min_separation} m"
            )

    def _topological_order(self) -> list[int]:
        """Follower indices ordered so that every parent comes before its children."""
        order: list[int] = []
        placed = {0}
        pending = list(range(self.num_followers))
        while pending:
            rest = [j for j in pending if int(self.parent_index[j]) not in placed]
            for j in pending:
                if int(self.parent_index[j]) in placed:
                    order.append(j)
            placed.update(j + 1 for j in order)
            if len(rest) == len(pending):  # unreachable after validation
                raise FormationError("formation has a cycle")
            pending = rest
        return order

    def _level(self, name: str) -> int:
        parent = {f.name: f.parent for f in self.followers}
        level, node = 0, name
        while node != self.leader:
            node, level = parent[node], level + 1
        return level


def subtree_radius(offsets: torch.Tensor, parent: torch.Tensor, depth: int) -> torch.Tensor:
    """How far each vehicle's descendants sit from it: ``(k, n)``, m (0 for a vehicle without
    followers). A heading swing of a vehicle at ``omega`` moves its farthest descendant's slot at
    about ``omega`` times this.

    Args:
        offsets: ``(k, n, 2)`` every vehicle's slot, m, any one frame (the leader's row included).
        parent: ``(k, N)`` each follower's parent, vehicle indices (0: the leader).
        depth: the trees' depth (levels below the leader); the walk up takes this many steps.
    """
    k, n = offsets.shape[:2]
    up = torch.cat((torch.zeros_like(parent[:, :1]), parent), dim=1)  # (k, n), the leader: itself
    node = torch.arange(n, device=offsets.device).expand(k, n)
    radius = torch.zeros(k, n, dtype=offsets.dtype, device=offsets.device)
    for _ in range(depth):  # tree levels, not vehicles: after step s, node is the s-th ancestor
        node = up.gather(1, node)
        above = offsets.gather(1, node.unsqueeze(-1).expand(-1, -1, 2))
        gap = torch.linalg.vector_norm(offsets - above, dim=-1)
        radius = radius.scatter_reduce(1, node, gap, "amax")
    return radius


def _follower_from_dict(i: int, entry: object) -> Follower:
    if not isinstance(entry, Mapping):
        raise FormationError(f"followers[{i}] must be a mapping, got {entry!r}")
    name = entry.get("name", f"follower_{i}")
    allowed = {"name", "parent", "distance", "type", "bearing", "bearing_deg"}
    unknown = set(entry) - allowed
    if unknown:
        raise FormationError(
            f"follower {name!r}: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}"
        )
    for key in ("parent", "distance"):
        if key not in entry:
            raise FormationError(f"follower {name!r}: missing {key!r}")
    given = [k for k in ("type", "bearing", "bearing_deg") if k in entry]
    if len(given) != 1:
        raise FormationError(
            f"follower {name!r}: give exactly one of 'type' (left/right), 'bearing' (rad) or "
            f"'bearing_deg', got {given or 'none'}"
        )
    if "type" in entry:
        kind = str(entry["type"]).lower()
        if kind not in _BEARINGS:
            raise FormationError(f"follower {name!r}: type must be 'left' or 'right', got {kind!r}")
        bearing = _BEARINGS[kind]
    elif "bearing" in entry:
        bearing = _number(name, "bearing", entry["bearing"])
    else:
        bearing = math.radians(_number(name, "bearing_deg", entry["bearing_deg"]))
    return Follower(
        str(name), str(entry["parent"]), _number(name, "distance", entry["distance"]), bearing
    )


def _number(name: str, key: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise FormationError(f"follower {name!r}: {key!r} must be a number, got {value!r}")
    return float(value)


def _recursive_followers(root: str, depth: int, distance: float) -> list[Follower]:
    if depth == 1:
        return [
            Follower(f"{root}.L", root, distance, LEFT),
            Follower(f"{root}.R", root, distance, RIGHT),
        ]
    core = _recursive_followers(root, depth - 1, distance)
    far = distance * 2 ** (depth - 1)
    left, right = f"{root}>L{depth - 1}", f"{root}>R{depth - 1}"
    return (
        core
        + [Follower(left, root, far, LEFT), Follower(right, root, far, RIGHT)]
        + _recursive_followers(left, depth - 1, distance)
        + _recursive_followers(right, depth - 1, distance)
    )


def _paper(n: int) -> Formation:
    rows = [
        ("f1", "leader", 20.0, LEFT),
        ("f2", "leader", 20.0, RIGHT),
        ("l1", "leader", 40.0, LEFT),
        ("l2", "leader", 40.0, RIGHT),
        ("f3", "l1", 20.0, LEFT),
        ("f4", "l1", 20.0, RIGHT),
        ("f5", "l2", 20.0, LEFT),
        ("f6", "l2", 20.0, RIGHT),
    ]
    return Formation([Follower(*r) for r in rows[: n - 1]])


PRESETS = {
    "paper-3": lambda: _paper(3),
    "paper-5": lambda: _paper(5),
    "paper-9": lambda: _paper(9),
    "recursive-27": lambda: Formation.recursive(3),
    "recursive-81": lambda: Formation.recursive(4),
}
"""Named formations for :meth:`Formation.preset`."""


def as_formation(formation: Formation | str | Mapping | Iterable) -> Formation:
    """Accepts a :class:`Formation`, a preset name, a file path, or a mapping."""
    if isinstance(formation, Formation):
        return formation
    if isinstance(formation, str | Path):
        text = str(formation)
        if text in PRESETS:
            return Formation.preset(text)
        if Path(text).suffix.lower() in (".yaml", ".yml", ".json"):
            return Formation.from_file(text)
        return Formation.preset(text)  # raises with the list of presets
    if isinstance(formation, Mapping):
        return Formation.from_dict(formation)
    raise FormationError(
        f"formation must be a Formation, a preset name, a file path or a mapping, got "
        f"{type(formation).__name__}"
    )
