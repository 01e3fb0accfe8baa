import math

import numpy as np
import pytest
import torch

from formation.sim.dynamics import unicycle_step, wrap_angle


def reference_step(x, y, psi, v, w, a, dt, vmin, vmax):
    """A plain scalar implementation of docs/task.md, *Vehicles and kinematics*, written
    independently of the torch one."""
    v2 = min(max(v + a * dt, vmin), vmax)
    vbar = 0.5 * (v + v2)
    if abs(w) < 1e-9:
        dx, dy = vbar * dt * math.cos(psi), vbar * dt * math.sin(psi)
    else:  # exact arc of radius vbar / w
        radius = vbar / w
        dx = radius * (math.sin(psi + w * dt) - math.sin(psi))
        dy = -radius * (math.cos(psi + w * dt) - math.cos(psi))
    psi2 = math.atan2(math.sin(psi + w * dt), math.cos(psi + w * dt))
    return x + dx, y + dy, psi2, v2


def step(pos, psi, v, w, a, dt=0.5, vmin=0.0, vmax=20.0):
    t = lambda z: torch.as_tensor(z, dtype=torch.float64)  # noqa: E731
    return unicycle_step(t(pos), t(psi), t(v), t(w), t(a), dt, vmin, vmax)


def test_straight_line():
    pos, psi, v = step([1.0, 2.0], 0.3, 10.0, 0.0, 0.0)
    assert torch.allclose(
        pos, torch.tensor([1 + 5 * math.cos(0.3), 2 + 5 * math.sin(0.3)], dtype=torch.float64)
    )
    assert float(psi) == pytest.approx(0.3)
    assert float(v) == 10.0


def test_full_circle_closes():
    w, dt = math.pi / 6, 0.5
    n = round(2 * math.pi / (w * dt))  # 24 steps
    pos = torch.tensor([3.0, -4.0], dtype=torch.float64)
    psi = torch.tensor(1.0, dtype=torch.float64)
    v = torch.tensor(10.0, dtype=torch.float64)
    radii = []
    for _ in range(n):
        pos, psi, v = unicycle_step(
            pos,
            psi,
            v,
            torch.tensor(w, dtype=torch.float64),
            torch.tensor(0.0, dtype=torch.float64),
            dt,
            0.0,
            20.0,
        )
        radii.append(pos.clone())
    assert torch.allclose(pos, torch.tensor([3.0, -4.0], dtype=torch.float64), atol=1e-9)
    assert float(psi) == pytest.approx(1.0, abs=1e-9)
    # every point lies on the circle of radius v / w around the centre
    centre = torch.tensor([3.0, -4.0]) + (10 / w) * torch.tensor([-math.sin(1.0), math.cos(1.0)])
    dist = torch.stack(radii).float().sub(centre).norm(dim=-1)
    assert torch.allclose(dist, torch.full_like(dist, 10 / w), atol=1e-3)


def test_small_turn_rate_has_no_singularity():
    for w in (1e-12, -1e-9, 1e-6):
        pos, psi, _ = step([0.0, 0.0], 0.0, 10.0, w, 0.0)
        assert torch.isfinite(pos).all()
        assert float(pos[0]) == pytest.approx(5.0, abs=1e-6)
    pos, psi, v = step([0.0, 0.0], 0.0, 10.0, 0.0, 0.0)
    assert torch.isfinite(pos).all()
    assert float(pos[0]) == 5.0 and float(pos[1]) == 0.0


def test_speed_clip_uses_mean_speed():
    pos, _, v = step([0.0, 0.0], 0.0, 19.8, 0.0, 1.0)  # 19.8 + 0.5 = 20.3 -> 20
    assert float(v) == 20.0
    assert float(pos[0]) == pytest.approx(0.5 * (19.8 + 20.0) * 0.5)
    _, _, v = step([0.0, 0.0], 0.0, 0.2, 0.0, -1.0)
    assert float(v) == 0.0


def test_matches_scalar_reference_on_random_states():
    rng = np.random.default_rng(0)
    n = 500
    x, y = rng.uniform(-250, 250, (2, n))
    psi = rng.uniform(-math.pi, math.pi, n)
    v = rng.uniform(0, 20, n)
    w = rng.uniform(-math.pi / 3, math.pi / 3, n)
    w[:20] = 0.0
    a = rng.uniform(-1, 1, n)
    pos, psi2, v2 = step(np.stack([x, y], -1), psi, v, w, a)
    for i in range(n):
        rx, ry, rpsi, rv = reference_step(x[i], y[i], psi[i], v[i], w[i], a[i], 0.5, 0.0, 20.0)
        assert float(pos[i, 0]) == pytest.approx(rx, abs=1e-9)
        assert float(pos[i, 1]) == pytest.approx(ry, abs=1e-9)
        assert math.cos(float(psi2[i]) - rpsi) == pytest.approx(1.0, abs=1e-12)
        assert float(v2[i]) == pytest.approx(rv)


def test_wrap_angle_interval():
    a = torch.tensor(
        [-math.pi, math.pi, 3 * math.pi, -3 * math.pi + 1e-3, 0.0, 7.0], dtype=torch.float64
    )
    w = wrap_angle(a)
    assert (w > -math.pi).all() and (w <= math.pi).all()
    assert float(w[0]) == pytest.approx(math.pi) and float(w[1]) == pytest.approx(math.pi)
    assert torch.allclose(torch.cos(w), torch.cos(a)) and torch.allclose(torch.sin(w), torch.sin(a))
