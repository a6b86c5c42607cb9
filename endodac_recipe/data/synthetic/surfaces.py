"""Exact ray casting against the synthetic tissue surfaces: a height field and a tube (lumen).

A ray is p(t) = o + t d with d = R K^-1 [u, v, 1]^T (camera-frame z of d is 1), so the root t of the
surface equation is the pixel's depth (mm). Roots are found by a bracketed, safeguarded Newton
iteration (Newton steps, bisection when a step leaves the bracket) to 1e-4 mm; where a ray could
meet a surface more than once (a tube wall with folds), a march to the first sign change brackets
the first hit. Shapes: origin (3, 1), dirs (3, N), t (N,), normals (3, N) of unit length facing the
camera side; all float32 torch tensors.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

from ..errors import DataError
from .configs import SurfaceConfig

__all__ = ["Buffers", "HeightField", "Tube", "dot", "normalise", "solve_bracketed"]


class Buffers:
    """Large intermediates reused across frames: a fresh 10 MB tensor per operation costs more in page
    faults than the arithmetic itself."""

    def __init__(self) -> None:
        self._store: dict[str, torch.Tensor] = {}

    def __call__(self, name: str, rows: int, cols: int) -> torch.Tensor:
        buf = self._store.get(name)
        if buf is None or buf.shape != (rows, cols):
            buf = self._store[name] = torch.empty(rows, cols)
        return buf


def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Column-wise dot product of (3, N) tensors, as (1, N)."""
    return (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).unsqueeze(0)


def normalise(a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(unit columns, lengths (1, N)) of a (3, N) tensor."""
    length = dot(a, a).sqrt_().clamp_min_(1e-9)
    return a / length, length


def solve_bracketed(
    fn: Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]],
    lo: torch.Tensor,
    hi: torch.Tensor,
    start: torch.Tensor | None = None,
    tol: float = 1e-4,
    ftol: float = 2e-5,
    max_iter: int = 60,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Roots of f on [lo, hi] (N,) with f(lo) <= 0 <= f(hi), vectorised: Newton steps, and bisection
    when a step would leave the bracket (non-finite steps fail that test too).

    ``fn(t, rows)`` returns (f, df/dt, extra (k, n)) at parameters t (n,) of the rays ``rows`` (n,)
    (indices into the N rays); a ray stops once |f| <= ``ftol`` (mm, about float32 resolution at
    100 mm) or its step is below ``tol`` (mm), and only unfinished rays are evaluated again.
    Returns (t (N,), extra (k, N) at each ray's last evaluation).
    """
    t = 0.5 * (lo + hi) if start is None else torch.minimum(torch.maximum(start, lo), hi)
    out_t = t.clone()
    out_extra = None
    rows = torch.arange(t.shape[0])
    for _ in range(max_iter):
        f, df, extra = fn(t, rows)
        if out_extra is None:
            out_extra = torch.empty(extra.shape[0], out_t.shape[0], dtype=extra.dtype)
        below = f < 0
        lo = torch.where(below, t, lo)
        hi = torch.where(below, hi, t)
        step = t - f / df
        t_new = torch.where((step >= lo) & (step <= hi), step, 0.5 * (lo + hi))
        converged = f.abs() <= ftol
        t_new = torch.where(converged, t, t_new)
        done = converged | ((t_new - t).abs() < tol)
        fin = done.nonzero().squeeze(1)
        if fin.numel():
            out_t.index_copy_(0, rows.index_select(0, fin), t_new.index_select(0, fin))
            out_extra.index_copy_(1, rows.index_select(0, fin), extra.index_select(1, fin))
        keep = (~done).nonzero().squeeze(1)
        if keep.numel() == 0:
            return out_t, out_extra  # type: ignore[return-value]
        rows, t, lo, hi = (x.index_select(0, keep) for x in (rows, t_new, lo, hi))
    worst = float((hi - lo).max())
    raise RuntimeError(f"ray casting did not converge (bracket still {worst:.3g} mm wide); report this config.")


class HeightField:
    """The surface z = plane_z + h(x, y), h a sum of random sinusoids with amplitudes proportional to
    wavelength, scaled to |h| <= ``amplitude_mm`` and |grad h| <= ``max_slope`` (sum |a| and
    sum |a| |k| bound them), seen from z < plane_z.

    A ray with d_z > |grad h|_max |d_xy| crosses it exactly once (f' > 0 below), so its root is its hit.
    """

    def __init__(
        self,
        rng: np.random.Generator,
        sc: SurfaceConfig,
        plane_z: float,
        *,
        amplitude_mm: float | None = None,
        max_slope: float | None = None,
        buffers: Buffers | None = None,
    ) -> None:
        self.plane_z = float(plane_z)
        self._buffer = buffers or Buffers()
        amplitude = sc.amplitude_mm if amplitude_mm is None else amplitude_mm
        max_slope = sc.max_slope if max_slope is None else max_slope
        lam = np.exp(rng.uniform(np.log(sc.wavelength_mm[0]), np.log(sc.wavelength_mm[1]), sc.num_modes))
        ang = rng.uniform(0, 2 * np.pi, sc.num_modes)
        k = (2 * np.pi / lam)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
        amp = lam * rng.uniform(0.5, 1.0, sc.num_modes)
        amp *= amplitude / amp.sum() if amp.sum() > 0 else 0.0
        slope = float(np.sum(np.abs(amp) * np.linalg.norm(k, axis=1)))
        if slope > max_slope:
            amp *= max_slope / slope
        self._k = torch.tensor(k, dtype=torch.float32)  # (M, 2)
        self._phi = torch.tensor(rng.uniform(0, 2 * np.pi, (sc.num_modes, 1)), dtype=torch.float32)
        self._a = torch.tensor(amp[None, :], dtype=torch.float32)  # (1, M)
        self._ak = torch.tensor((amp[:, None] * k).T, dtype=torch.float32)  # (2, M): gradient weights
        #: max |h| (mm) and max |grad h| over the whole surface.
        self.bound = float(np.abs(amp).sum())
        self.slope = float(np.sum(np.abs(amp) * np.linalg.norm(k, axis=1)))

    def height(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """h (N,) and grad h (2, N) at points xy (2, N)."""
        m, n = self._k.shape[0], xy.shape[1]
        phase = torch.mm(self._k, xy, out=self._buffer("h_phase", m, n)).add_(self._phi)  # (M, N)
        h = (self._a @ torch.sin(phase, out=self._buffer("h_sin", m, n))).squeeze(0)
        grad = self._ak @ torch.cos(phase, out=self._buffer("h_cos", m, n))  # (2, N)
        return h, grad

    def unique_hit(self, dirs: torch.Tensor) -> torch.Tensor:
        """(N,) bool: rays that cross the surface exactly once (d_z > slope |d_xy|)."""
        return dirs[2] > self.slope * torch.sqrt(dirs[0] ** 2 + dirs[1] ** 2) + 1e-6

    def cast(self, origin: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Depth t (N,) and unit normal (3, N) of every ray; each must satisfy :meth:`unique_hit`.

        Raises:
            DataError: the camera is inside the surface's height range, or a ray could meet it twice.
        """
        oz = float(origin[2, 0])
        top = self.plane_z - self.bound - oz
        if top <= 1.0:
            raise DataError(
                "synthetic camera is inside the surface; increase SurfaceConfig.distance_mm or lower the "
                "trajectory speed."
            )
        if not bool(self.unique_hit(dirs).all()):
            raise DataError(
                "synthetic camera looks too obliquely at a wall (a ray could meet it twice); lower "
                "TrajectoryConfig.max_tilt_deg, SurfaceConfig.oblique_tilt_deg or the slope bounds."
            )
        dz = dirs[2]
        lo = top / dz
        hi = (self.plane_z + self.bound - oz) / dz + 1e-3

        def fn(t: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            d = dirs if rows.shape[0] == dirs.shape[1] else dirs.index_select(1, rows)
            h, grad = self.height(origin[:2] + t * d[:2])
            f = oz + t * d[2] - self.plane_z - h
            df = d[2] - grad[0] * d[0] - grad[1] * d[1]
            return f, df, grad

        t, grad = solve_bracketed(fn, lo, hi, start=(self.plane_z - oz) / dz)
        normal, _ = normalise(torch.cat([grad, -torch.ones_like(grad[:1])], 0))
        return t, normal


_MIN_STEP_MM = 0.05
_MAX_MARCH = 2000


class Tube:
    """The inside of a tube along z: radius r(z, theta) = R (1 + sum b cos(kappa z + m theta + psi)
    - F w(theta) g(z)), closed by an end wall (a :class:`HeightField`) at z = ``end.plane_z``.

    ``g(z) = ((1 + cos(2 pi z / lambda + phi)) / 2)^4`` are ring folds (haustra) of relative height F
    (0 without folds), ``w(theta) = 0.75 + 0.25 cos(theta - theta_0)`` makes them deeper on one side.
    The camera must stay inside radius R (1 - bump - F).
    """

    _FOLD_POWER = 4.0

    def __init__(
        self,
        rng: np.random.Generator,
        sc: SurfaceConfig,
        end: HeightField,
        *,
        folds: bool,
        buffers: Buffers | None = None,
    ) -> None:
        self.end = end
        self._buffer = buffers or Buffers()
        self.radius = sc.tube_radius_mm
        n_t = sc.num_modes
        t_lam = np.exp(rng.uniform(np.log(sc.tube_wavelength_mm[0]), np.log(sc.tube_wavelength_mm[1]), n_t))
        b = rng.uniform(0.5, 1.0, n_t)
        b *= sc.tube_bump / b.sum()
        kappa = 2 * np.pi / t_lam * rng.choice([-1.0, 1.0], n_t)
        m_theta = rng.integers(1, 6, n_t).astype(np.float64)  # integers, so theta wraps
        self._freq = torch.tensor(np.stack([kappa, m_theta], 1), dtype=torch.float32)  # (M, 2): z, theta
        self._psi = torch.tensor(rng.uniform(0, 2 * np.pi, (n_t, 1)), dtype=torch.float32)
        self._b = torch.tensor(b[None, :], dtype=torch.float32)  # (1, M)
        self._bk = torch.tensor(np.stack([b * kappa, b * m_theta]), dtype=torch.float32)  # (2, M)
        spacing = float(rng.uniform(*sc.fold_spacing_mm))
        self.fold_depth = sc.fold_depth if folds else 0.0
        self._fold_k = 2 * np.pi / spacing
        self._fold_phi = float(rng.uniform(0, 2 * np.pi))
        self._fold_theta0 = float(rng.uniform(0, 2 * np.pi))
        #: radii (mm) between which the wall lies.
        self.r_min = self.radius * (1 - sc.tube_bump - self.fold_depth)
        self.r_max = self.radius * (1 + sc.tube_bump)
        # Bounds on |dr/dz| and |dr/dtheta| (mm, mm/rad): d(base^4)/dz = -2 k base^3 sin(phase), and
        # base^3 |sin| = ((1 + c) / 2)^3 sqrt(1 - c^2) peaks at c = 3/4 (about 0.443).
        fold_slope = 2 * self._fold_k * (1.75**3 / 8 * math.sqrt(1 - 0.75**2)) * 1.001
        self._r_z_bound = self.radius * float(np.sum(b * np.abs(kappa)) + fold_slope * self.fold_depth)
        self._r_theta_bound = self.radius * float(np.sum(b * m_theta) + 0.25 * self.fold_depth)

    def _radius(self, z: torch.Tensor, theta: torch.Tensor, derivatives: bool):
        m, n = self._freq.shape[0], z.shape[0]
        phase = torch.addmm(self._psi, self._freq, torch.stack([z, theta]), out=self._buffer("t_phase", m, n))
        radius0 = self.radius
        r = radius0 * (1 + (self._b @ torch.cos(phase)).squeeze(0))
        r_z = r_theta = None
        if derivatives:
            r_z, r_theta = -radius0 * (self._bk @ torch.sin(phase))  # d r / d z, d r / d theta
        if self.fold_depth > 0:
            fphase = self._fold_k * z + self._fold_phi
            base = 0.5 * (1 + torch.cos(fphase))
            base3 = base * base.square()
            w = 0.75 + 0.25 * torch.cos(theta - self._fold_theta0)
            amp = radius0 * self.fold_depth
            r = r - amp * w * (base3 * base)
            if derivatives:
                dg = (-2.0 * self._fold_k) * base3 * torch.sin(fphase)  # d (base^4) / d z
                r_z = r_z - amp * w * dg
                r_theta = r_theta + (0.25 * amp) * torch.sin(theta - self._fold_theta0) * (base3 * base)
        return r, r_z, r_theta

    def wall(self, p: torch.Tensor, d: torch.Tensor | None = None, radial: bool = False):
        """F = rho - r at points p (3, N) (< 0 inside); ``radial``: (F, rho); with a direction d (3, N)
        the tuple (F, dF/dt, (rho, dr/dz, dr/dtheta))."""
        x, y, z = p[0], p[1], p[2]
        rho = torch.sqrt(x * x + y * y).clamp_min(1e-6)
        theta = torch.atan2(y, x)
        r, r_z, r_theta = self._radius(z, theta, derivatives=d is not None)
        f = rho - r
        if d is None:
            return (f, rho) if radial else f
        drho = (x * d[0] + y * d[1]) / rho
        dtheta = (x * d[1] - y * d[0]) / (rho * rho)
        df = drho - r_z * d[2] - r_theta * dtheta
        return f, df, (rho, r_z, r_theta)

    def _march(
        self, origin: torch.Tensor, d: torch.Tensor, lo: torch.Tensor, end: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """First sign change of F on [lo, end] per ray (F(lo) < 0, rho >= r_min on the whole range).

        Steps of max(-F / L, 0.05 mm), L a bound on |dF/dt| along the step (|drho/dt| <= |d_xy|,
        |dtheta/dt| <= |d_xy| / rho, and the bounds on |dr/dz|, |dr/dtheta| from the amplitudes), so no
        crossing is stepped over (short of a graze that dips less than 0.025 L mm into the wall); rays
        leave the march once they cross.

        Returns:
            found (N,) bool, the bracket's ends (N,) and a start inside it (regula falsi).
        """
        found = torch.zeros_like(lo, dtype=torch.bool)
        b_lo, b_hi, start = lo.clone(), end.clone(), 0.5 * (lo + end)
        active = torch.arange(lo.shape[0])
        d_xy = torch.sqrt(d[0] ** 2 + d[1] ** 2)
        z_term = d[2].abs() * self._r_z_bound
        t_a, end_a, d_a, dxy_a, z_a = lo, end, d, d_xy, z_term
        f_a, rho_a = self.wall(origin + t_a * d_a, radial=True)
        for _ in range(_MAX_MARCH):
            if active.numel() == 0:
                break
            # rho only grows past t_lo (the line's distance to the axis is convex), so the current rho
            # bounds |dtheta/dt| <= |d_xy| / rho for the whole step.
            lip = dxy_a * (1 + self._r_theta_bound / rho_a) + z_a
            t_next = torch.minimum(t_a + torch.clamp_min(-f_a / lip, _MIN_STEP_MM), end_a)
            f_next, rho_next = self.wall(origin + t_next * d_a, radial=True)
            hit = f_next >= 0
            sel = hit.nonzero().squeeze(1)
            if sel.numel():
                rows = active.index_select(0, sel)
                t0, t1 = t_a.index_select(0, sel), t_next.index_select(0, sel)
                f0, f1 = f_a.index_select(0, sel), f_next.index_select(0, sel)
                b_lo.index_copy_(0, rows, t0)
                b_hi.index_copy_(0, rows, t1)
                start.index_copy_(0, rows, t0 + (t1 - t0) * (-f0 / (f1 - f0).clamp_min(1e-12)))
                found.index_fill_(0, rows, True)
            keep = ((~hit) & (t_next < end_a)).nonzero().squeeze(1)
            active = active.index_select(0, keep)
            t_a, end_a, dxy_a, z_a, f_a, rho_a = (
                x.index_select(0, keep) for x in (t_next, end_a, dxy_a, z_a, f_next, rho_next)
            )
            d_a = d_a.index_select(1, keep)
        else:
            raise RuntimeError("the first-hit march did not finish; report this config.")
        return found, b_lo, b_hi, start

    def cast(self, origin: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Depth t (N,) and unit normal (3, N): the first hit of the wall or the end wall.

        The wall is searched up to where a ray enters the end wall's height range; only rays that get
        that far are cast against the end wall, and the wall before it is searched again.

        Raises:
            DataError: the camera is outside the open lumen, or a ray that reaches the end wall
                could meet it twice.
        """
        c0 = float(origin[0, 0] ** 2 + origin[1, 0] ** 2)
        if c0 >= self.r_min**2:
            raise DataError("synthetic camera left the lumen; lower the trajectory speed or SurfaceConfig.fold_depth.")
        a = (dirs[0] ** 2 + dirs[1] ** 2).clamp_min(1e-12)
        b = 2 * (origin[0] * dirs[0] + origin[1] * dirs[1])

        def exit_time(radius: float) -> torch.Tensor:
            return (-b + torch.sqrt(b * b - 4 * a * (c0 - radius**2))) / (2 * a)

        t_lo = exit_time(self.r_min)
        t_hi = exit_time(self.r_max) + 1e-3
        oz = float(origin[2, 0])
        inf = torch.full_like(t_lo, float("inf"))
        t_top = torch.where(dirs[2] > 0, (self.end.plane_z - self.end.bound - oz) / dirs[2].clamp_min(1e-12), inf)
        t = torch.full_like(t_lo, float("nan"))
        normal = torch.zeros_like(dirs)
        found = torch.zeros_like(t_lo, dtype=torch.bool)
        bracket = [t_lo.clone(), t_hi.clone(), t_lo.clone()]  # lo, hi, start

        def march(rows: torch.Tensor, lo: torch.Tensor, end: torch.Tensor) -> None:
            hit, *ends = self._march(origin, dirs.index_select(1, rows), lo, end)
            found.index_copy_(0, rows, hit)
            for dest, value in zip(bracket, ends):
                dest.index_copy_(0, rows, value)

        # 1. The wall before the end wall's height range (the only hit of most rays).
        rows = (t_lo < t_top).nonzero().squeeze(1)
        march(rows, t_lo.index_select(0, rows), torch.minimum(t_hi, t_top).index_select(0, rows))
        # 2. Rays that reach the end wall's range: the end wall, and the wall between there and it.
        rest = (~found).nonzero().squeeze(1)
        if rest.numel():
            d_rest = dirs.index_select(1, rest)
            if not bool(self.end.unique_hit(d_rest).all()):
                raise DataError(
                    "synthetic camera looks too obliquely at the lumen's end wall (a ray could meet it twice); "
                    "lower SurfaceConfig.max_slope or the tilt of the view."
                )
            t_cap, n_cap = self.end.cast(origin, d_rest)
            t.index_copy_(0, rest, t_cap)
            normal.index_copy_(1, rest, n_cap)
            start = torch.maximum(t_lo.index_select(0, rest), t_top.index_select(0, rest))
            late = (start < t_cap).nonzero().squeeze(1)
            rows = rest.index_select(0, late)
            march(
                rows,
                start.index_select(0, late),
                torch.minimum(t_hi.index_select(0, rows), t_cap.index_select(0, late)),
            )
        sel = found.nonzero().squeeze(1)
        if sel.numel():
            dd = dirs.index_select(1, sel)

            def fn(tt: torch.Tensor, rows: torch.Tensor):
                d = dd if rows.shape[0] == dd.shape[1] else dd.index_select(1, rows)
                f, df, extra = self.wall(origin + tt * d, d)
                return f, df, torch.stack(extra)

            lo, hi, guess = (x.index_select(0, sel) for x in bracket)
            t_wall, (rho, r_z, r_theta) = solve_bracketed(fn, lo, hi, start=guess)
            p = origin + t_wall * dd
            x, y = p[0], p[1]
            grad = torch.stack([x / rho + r_theta * y / rho**2, y / rho - r_theta * x / rho**2, -r_z])
            n_wall, _ = normalise(-grad)  # F = rho - r grows outwards; the visible side faces inwards
            t.index_copy_(0, sel, t_wall)
            normal.index_copy_(1, sel, n_wall)
        if not bool(torch.isfinite(t).all()):
            raise DataError("a synthetic ray left the lumen without a hit; report this config.")
        return t, normal
