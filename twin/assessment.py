"""The six assessment criteria of a trial (paper section 4.5, eqs. 26-35).

Pure numpy/scipy on the recorded tip samples ``xi_t`` (M x 3, metres) taken
at a constant step ``dt_s``:

1. ``t_tot_s``: time to reach the goal (first sample within ``goal_radius_m``
   of the stone; the whole trial when it never gets there).
2. ``path_length_m``: sum of |xi_m - xi_{m-1}| (eqs. 27-28).
3. ``mean_velocity_m_s``: v_m = |xi_{m+1} - xi_{m-1}| / (2 dt) (eq. 29),
   averaged over the interior samples (eq. 30).
4. ``mean_acceleration_m_s2``: a_m = |v_{m+1} - v_{m-1}| / (2 dt) (eq. 31),
   averaged (eq. 32). As in the paper this is the rate of change of the
   speed magnitude, not the magnitude of the acceleration vector.
5. ``mean_deviation_m``: distance from each sample to the closest point of
   the idealised path xi_I, a Savitzky-Golay smoothing of the user's own path
   (eq. 33), averaged (eq. 34). The paper gives no window; the default is
   0.5 s of samples, cubic, shrunk to fit short trials.
6. ``targeting_accuracy_m``: distance from the stone to the closest tip
   sample (eq. 35).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.signal import savgol_filter


class AssessmentError(ValueError):
    """A trial that cannot be scored (too few samples, NaN, bad step)."""


@dataclass(frozen=True)
class TrialScore:
    t_tot_s: float
    path_length_m: float
    mean_velocity_m_s: float
    mean_acceleration_m_s2: float
    mean_deviation_m: float
    targeting_accuracy_m: float
    reached_goal: bool

    def as_dict(self) -> dict:
        return asdict(self)

    def table_mm(self) -> str:
        """The criteria in the units of the paper's Table 3."""
        return (
            f"t_tot {self.t_tot_s:.2f} s | path {self.path_length_m * 1e3:.1f} mm | "
            f"mean v {self.mean_velocity_m_s * 1e3:.2f} mm/s | mean a {self.mean_acceleration_m_s2 * 1e3:.2f} mm/s^2 | "
            f"deviation {self.mean_deviation_m * 1e3:.2f} mm | targeting {self.targeting_accuracy_m * 1e3:.2f} mm"
            + ("" if self.reached_goal else " | goal NOT reached")
        )


def idealised_path(xi: np.ndarray, dt_s: float, window_s: float = 0.5, polyorder: int = 3) -> np.ndarray:
    """Savitzky-Golay smoothing of the path (criterion 5's xi_I)."""
    m = len(xi)
    win = max(polyorder + 2, int(round(window_s / dt_s)) | 1)
    if win > m:
        win = m if m % 2 else m - 1
    if win <= polyorder:
        return xi.copy()
    return savgol_filter(xi, win, polyorder, axis=0, mode="interp")


def _closest_on_polyline(points: np.ndarray, line: np.ndarray, near: int = 8) -> np.ndarray:
    """Distance from each point to the polyline ``line`` (closest point along it).

    Exact, in O(M log M) for a path and its smoothing: a point's distance to the segments of index
    ``i - near .. i + near`` bounds its answer from above, and only the segments that can beat that
    bound (their start point within the bound plus the longest segment, from a k-d tree) are tried."""
    from scipy.spatial import cKDTree

    a, b = line[:-1], line[1:]
    ab = b - a
    den = np.einsum("ij,ij->i", ab, ab)
    den[den == 0.0] = 1.0
    n_seg = len(a)

    def dist2(pi: np.ndarray, si: np.ndarray) -> np.ndarray:
        """Squared distance from points[pi] to segments si (pairs)."""
        p, aa, vv = points[pi], a[si], ab[si]
        t = np.clip(np.einsum("ij,ij->i", p - aa, vv) / den[si], 0.0, 1.0)
        d = aa + t[:, None] * vv - p
        return np.einsum("ij,ij->i", d, d)

    m = len(points)
    centre = np.minimum(np.arange(m), n_seg - 1)
    offsets = np.arange(-near, near + 1)
    local = np.clip(centre[:, None] + offsets[None, :], 0, n_seg - 1)
    pi = np.repeat(np.arange(m), local.shape[1])
    bound2 = dist2(pi, local.ravel()).reshape(m, -1).min(axis=1)
    longest = float(np.sqrt(den.max()))
    cands = cKDTree(a).query_ball_point(points, np.sqrt(bound2) + longest + 1e-12)
    counts = np.fromiter((len(c) for c in cands), dtype=np.intp, count=m)
    best2 = bound2
    if counts.sum():
        si = np.fromiter((j for c in cands for j in c), dtype=np.intp, count=int(counts.sum()))
        pj = np.repeat(np.arange(m), counts)
        d2 = dist2(pj, si)
        cand_best = np.full(m, np.inf)
        np.minimum.at(cand_best, pj, d2)
        best2 = np.minimum(bound2, cand_best)
    return np.sqrt(best2)


def score_trial(xi_t, dt_s: float, stone_m, goal_radius_m: float = 0.002, sg_window_s: float = 0.5) -> TrialScore:
    """Score one trial; raises :class:`AssessmentError` for unusable input."""
    xi = np.asarray(xi_t, dtype=float)
    if xi.ndim != 2 or xi.shape[1] != 3:
        raise AssessmentError(f"tip samples must be an (M, 3) array in metres, got shape {xi.shape}")
    if len(xi) < 5:
        raise AssessmentError(f"a trial needs at least 5 tip samples to score, got {len(xi)}")
    if not np.all(np.isfinite(xi)):
        raise AssessmentError("tip samples contain NaN or inf")
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise AssessmentError(f"dt_s must be a positive time step in seconds, got {dt_s}")
    stone = np.asarray(stone_m, dtype=float)
    if stone.shape != (3,) or not np.all(np.isfinite(stone)):
        raise AssessmentError(f"stone_m must be a finite 3-vector, got {stone_m!r}")

    steps = np.linalg.norm(np.diff(xi, axis=0), axis=1)  # eqs. 27-28
    v = np.linalg.norm(xi[2:] - xi[:-2], axis=1) / (2 * dt_s)  # eq. 29
    a = np.abs(v[2:] - v[:-2]) / (2 * dt_s)  # eq. 31
    dist_to_stone = np.linalg.norm(xi - stone, axis=1)
    reached = np.nonzero(dist_to_stone <= goal_radius_m)[0]
    t_tot = (reached[0] if reached.size else len(xi) - 1) * dt_s
    ideal = idealised_path(xi, dt_s, sg_window_s)
    eps = _closest_on_polyline(xi, ideal)  # eq. 33
    return TrialScore(
        t_tot_s=float(t_tot),
        path_length_m=float(steps.sum()),
        mean_velocity_m_s=float(v.mean()),  # eq. 30
        mean_acceleration_m_s2=float(a.mean()) if a.size else 0.0,  # eq. 32
        mean_deviation_m=float(eps.mean()),  # eq. 34
        targeting_accuracy_m=float(dist_to_stone.min()),  # eq. 35
        reached_goal=bool(reached.size),
    )
