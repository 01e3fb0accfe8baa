"""The formation tree: who follows whom, and where (docs/task.md, *Formation*).

A :class:`Formation` is a tree rooted at the leader. Every follower ``j`` has a parent
``P(j)`` (the leader or another follower) and a slot in the parent's body frame at distance
``d_j`` (m) and bearing ``beta_j`` (rad, measured from the parent's heading, positive to the
left). Its desired position is ``p*_j = p_P + d_j (cos(psi_P + beta_j), sin(psi_P + beta_j))``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import torch
import yaml

__all__ = ["Follower", "Formation", "FormationError", "LEFT", "RIGHT", "PRESETS", "subtree_radius"]

LEFT = 3 * math.pi / 4
"""The paper's "Left" follower: behind the parent, 45 degrees off its backward axis, to the left."""
RIGHT = -3 * math.pi / 4
"""The paper's "Right" follower, mirrored."""

_BEARINGS = {"left": LEFT, "right": RIGHT}


class FormationError(ValueError):
    """A formation that cannot be simulated: the message names the offending vehicle."""


@dataclasses.dataclass(frozen=True)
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
        self._validate()  # sets parent_index and levels
        self.distances = torch.tensor([f.distance for f in self.followers], dtype=torch.float32)
        self.bearings = torch.tensor([f.bearing for f in self.followers], dtype=torch.float32)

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
        if int(depth) != depth or depth < 1 or not distance > 0:
            raise FormationError(
                f"a recursive formation needs an integer depth >= 1 and a distance > 0 m, got "
                f"depth={depth!r}, distance={distance!r}"
            )
        raw = _recursive_followers("leader", int(depth), float(distance))
        rename = {f.name: f"f{i + 1}" for i, f in enumerate(raw)} | {"leader": "leader"}
        return cls([Follower(rename[f.name], rename[f.parent], f.distance, f.bearing) for f in raw])

    @classmethod
    def chain(
        cls, num_vehicles: int, distance: float = 20.0, bearing: float = math.pi
    ) -> Formation:
        """Each vehicle follows the previous one: follower ``f{k}`` sits at ``distance`` (m) and
        ``bearing`` (rad) from ``f{k-1}`` (``f1`` from the leader). ``bearing=pi`` is a single
        file behind the leader, ``LEFT``/``RIGHT`` an echelon, ``pi/2`` a one-sided line abreast.

        Example:
            >>> Formation.chain(4).nominal_offsets()[:, 1].tolist()
            [0.0, -20.0, -40.0, -60.0]
        """
        names = ["leader"] + [f"f{k}" for k in range(1, _count(num_vehicles))]
        pairs = zip(names[:-1], names[1:], strict=True)
        return cls([Follower(c, p, float(distance), float(bearing)) for p, c in pairs])

    @classmethod
    def line(cls, num_vehicles: int, spacing: float = 20.0) -> Formation:
        """A line abreast, the leader in its middle: odd followers ``f1, f3, ...`` extend it to the
        leader's left, even ones to its right, each at ``spacing`` (m) beside its inner
        neighbour, which is its parent (bearing ``+-pi/2``). Its width is about
        ``(num_vehicles - 1) * spacing``: ``line(5)`` has its slots 20 and 40 m to each side.
        """
        names = [f"f{k}" for k in range(1, _count(num_vehicles))]
        sides = [math.pi / 2 * (-1) ** k for k in range(len(names))]  # f1 left, f2 right, ...
        rows = zip(names, ["leader", "leader"] + names, sides, strict=False)  # f{k+2} follows f{k}
        return cls([Follower(c, p, float(spacing), b) for c, p, b in rows])

    @classmethod
    def random(
        cls,
        num_vehicles: int,
        seed: int = 0,
        *,
        distances: tuple[float, float] = (15.0, 40.0),
        bearings: tuple[float, float] = (math.pi / 2, math.pi),
        max_depth: int | None = None,
        min_separation: float = 10.0,
        max_tries: int = 100,
    ) -> Formation:
        """A random valid tree of ``num_vehicles``, the same for the same arguments.

        Followers ``f1, f2, ...`` are placed in turn, each with a parent drawn uniformly among
        the vehicles placed before it (the leader included) whose level is below ``max_depth``,
        a distance uniform in ``distances`` (m) and a bearing whose size is uniform in
        ``bearings`` (rad, in ``[0, pi]``), on the left (+) or right (-) with equal odds: the
        default puts every slot beside or behind its parent, ``(0, pi)`` anywhere. A follower
        whose slot comes within ``min_separation`` (m) of another vehicle's is drawn again, its
        parent too, at most ``max_tries`` times. The draws come from a ``random.Random(seed)``.

        Raises:
            FormationError: arguments out of range, or a follower that found no free slot in
                ``max_tries`` draws (the message names it and the bounds).

        Example:
            >>> Formation.random(12, seed=3) == Formation.random(12, seed=3)
            True
        """
        n = _count(num_vehicles)
        (d_lo, d_hi), (b_lo, b_hi) = map(float, distances), map(float, bearings)
        ok = 0 < d_lo <= d_hi < math.inf and 0 <= b_lo <= b_hi <= math.pi and min_separation >= 0
        if not ok or max_tries < 1 or (max_depth is not None and max_depth < 1):
            raise FormationError(
                "Formation.random: need 0 < distances[0] <= distances[1], 0 <= bearings[0] <= "
                "bearings[1] <= pi, min_separation >= 0, max_tries >= 1, max_depth >= 1 or None"
            )
        rng, rows, points, levels = random.Random(seed), [], [(0.0, 0.0)], [0]
        for k in range(1, n):
            parents = [i for i, level in enumerate(levels) if level < (max_depth or n)]
            for _ in range(max_tries):
                p, d = rng.choice(parents), rng.uniform(d_lo, d_hi)
                bearing = rng.choice((1.0, -1.0)) * rng.uniform(b_lo, b_hi)
                xy = (points[p][0] - d * math.sin(bearing), points[p][1] + d * math.cos(bearing))
                # the margin keeps the constructor's float32 check of the same gaps passing
                if all(math.dist(xy, q) >= min_separation + 1e-3 for q in points):
                    break
            else:
                raise FormationError(
                    f"Formation.random: follower f{k} of {n} found no slot {min_separation} m from "
                    f"the others in {max_tries} draws (distances {distances} m, bearings {bearings}"
                    f" rad, max_depth {max_depth}): allow more depth, room or fewer vehicles"
                )
            rows.append(Follower(f"f{k}", f"f{p}" if p else "leader", d, bearing))
            points.append(xy)
            levels.append(levels[p] + 1)
        return cls(rows, min_separation=min_separation)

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
        if unknown := set(data) - {"leader", "followers", "min_separation"}:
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
        rows = [dataclasses.asdict(f) for f in self.followers]  # name, parent, distance, bearing
        return {"leader": self.leader, "min_separation": self.min_separation, "followers": rows}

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
            f, p = self.followers[j], int(self.parent_index[j])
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
                    raise FormationError(f"follower {f.name!r} has the leader's name")
                raise FormationError(f"two vehicles are named {f.name!r}")
            seen.add(f.name)
        for f in self.followers:
            if f.parent not in seen:
                raise FormationError(f"follower {f.name!r}: unknown parent {f.parent!r}")
            if not (math.isfinite(f.distance) and f.distance > 0):
                raise FormationError(
                    f"follower {f.name!r}: slot distance must be > 0 m, got {f.distance!r}"
                )
            if not math.isfinite(f.bearing):
                raise FormationError(f"follower {f.name!r}: bearing must be finite")
        parent, levels = {f.name: f.parent for f in self.followers}, []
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
            levels.append(len(path))
        self.levels = torch.tensor(levels, dtype=torch.long)
        self.parent_index = torch.tensor(
            [self.names.index(f.parent) for f in self.followers], dtype=torch.long
        )
        offsets = self.nominal_offsets().to(torch.float64)
        gap = torch.cdist(offsets, offsets).fill_diagonal_(math.inf)
        i, j = divmod(int(torch.argmin(gap)), self.num_vehicles)
        if float(gap[i, j]) < self.min_separation:
            a, b = sorted((i, j))
            raise FormationError(
                f"slots of {self.names[a]!r} and {self.names[b]!r} overlap: "
                f"{float(gap[i, j]):.2f} m apart, less than min_separation={self.min_separation} m"
            )

    def _topological_order(self) -> list[int]:
        """Follower indices by tree level (parents before children), in group order."""
        return sorted(range(self.num_followers), key=lambda j: int(self.levels[j]))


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


def _count(num_vehicles: int) -> int:
    if isinstance(num_vehicles, bool) or int(num_vehicles) != num_vehicles or num_vehicles < 2:
        raise FormationError(f"a formation needs an integer >= 2 vehicles, got {num_vehicles!r}")
    return int(num_vehicles)


def _follower_from_dict(i: int, entry: object) -> Follower:
    if not isinstance(entry, Mapping):
        raise FormationError(f"followers[{i}] must be a mapping, got {entry!r}")
    name = entry.get("name", f"follower_{i}")
    allowed = {"name", "parent", "distance", "type", "bearing", "bearing_deg"}
    if unknown := set(entry) - allowed:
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
    distance = _number(name, "distance", entry["distance"])
    return Follower(str(name), str(entry["parent"]), distance, bearing)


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
        if Path(formation).suffix.lower() in (".yaml", ".yml", ".json"):
            return Formation.from_file(formation)
        return Formation.preset(str(formation))  # raises with the list of presets
    if isinstance(formation, Mapping):
        return Formation.from_dict(formation)
    raise FormationError(
        f"formation must be a Formation, a preset name, a file path or a mapping, got "
        f"{type(formation).__name__}"
    )
