"""Inverse-compositional Lucas-Kanade on SE(3): align event images to a template, coarse to fine.

The pose is ``T_cr`` (reference -> current camera). For keypoint q of a :class:`Template` the
residual in a view v (left, optionally right) is

    r_q = E_v(π_v(T_v_cur · T_cr · P_q)) - M(q)

Residuals whose keypoint leaves its view (or falls behind it) are skipped, as in EVO, and the cost
is their mean over the rest (``skip_outside=False``: counted with E = 0 instead).

The Jacobian of the template warp ``M(π(exp(xi^) P_q))`` is precomputed once per template, so an
iteration is one gather plus a 6x6 solve. Levenberg-Marquardt on the robust cost:

    δ = (Σ w JᵀJ + λ diag)^-1 Σ w Jᵀ r,   T_cr <- T_cr · exp(-δ^)   (exact composition)

and a step is accepted only if the robust cost drops. Iterations stop on a small accepted step
(‖δ_φ‖ < step_tol_rad and ‖δ_ρ‖ < step_tol_rel · median depth), a small relative cost decrease, a
small rejected step (``rejected_step_tol_*``), or ``max_iterations``. A stage's whole LM loop is one
compiled (numba) call: per iteration, the Python around a 0.2-0.5 ms evaluation had cost a third as
much again. A trial step first costs only the residuals and weights; Σ w JᵀJ and Σ w Jᵀ r are summed
from them once the step is kept (a quarter of an evaluation that a rejected step does not pay).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from core.errors import ConfigError
from geometry.camera import PinholeCamera
from tracking.robust import RobustLoss, robust_loss
from tracking.template import Template


@dataclass(frozen=True)
class Stage:
    """One coarse-to-fine stage: the event image's pyramid level, the blur σ [full-res px], iterations."""

    level: int
    sigma_px: float
    max_iterations: int

    def __post_init__(self) -> None:
        if self.level < 0 or self.sigma_px <= 0 or self.max_iterations < 1:
            raise ConfigError(f"stage needs level >= 0, sigma_px > 0 and max_iterations >= 1, got {self}")


@dataclass(frozen=True)
class AlignConfig:
    """Parameters of the IC-LK / LM alignment.

    Attributes:
        stages: coarse to fine (default: σ 3 px at level 1, then 1.5 px and 1 px at full resolution).
        robust: ``"huber"``, ``"tukey"`` or ``"none"``; ``robust_scale`` is its threshold (residual units).
        residual_gate: residuals ``r >= gate`` (events where the template is empty) get weight 0 (EVO 0.95).
        lambda_init, lambda_max: LM damping (relative to diag(H)); stop when a step fails at lambda_max.
        step_tol_rad, step_tol_rel: convergence on the step (rotation [rad]; translation / median depth).
        cost_tol: convergence on the relative decrease of the robust cost.
        rejected_step_tol_rad, rejected_step_tol_rel: a rejected step smaller than this (rotation [rad];
            translation / median depth) ends the stage (1e-4 rad: 0.06 px at DSEC's 640x480). At that
            scale the cost is rough (bilinear kinks, keypoints entering and leaving the view, the
            gate), so ever more damped steps only probe the roughness: without this rule two thirds of
            the evaluations were such rejections (median 9 rejected of 13 per stage on the synthetic
            street), for the same ATE. 0 turns it off (the relocaliser does, to rank its hypotheses
            by fully converged costs).
        inlier_threshold: |r| below this counts a keypoint as an inlier (diagnostics only).
        skip_outside: skip residuals outside their view, as EVO (default). False counts them with E = 0
            (a sum over a fixed set), which pulls map parts that leave the view inwards: on the 10 s
            synthetic street 4.0 vs 1.7 cm ATE.
    """

    stages: tuple[Stage, ...] = (Stage(1, 3.0, 25), Stage(0, 1.5, 25), Stage(0, 1.0, 15))
    robust: RobustLoss = "huber"
    robust_scale: float = 0.5
    residual_gate: float | None = 0.95
    lambda_init: float = 1e-4
    lambda_max: float = 1e3
    step_tol_rad: float = 1e-5
    step_tol_rel: float = 1e-5
    cost_tol: float = 1e-5
    rejected_step_tol_rad: float = 1e-4
    rejected_step_tol_rel: float = 1e-4
    inlier_threshold: float = 0.3
    skip_outside: bool = True

    def __post_init__(self) -> None:
        if not self.stages:
            raise ConfigError("AlignConfig needs at least one stage")
        if self.robust not in ("huber", "tukey", "none"):
            raise ConfigError(f"robust must be 'huber', 'tukey' or 'none', got {self.robust!r}")
        if not self.robust_scale > 0:
            raise ConfigError(f"robust_scale must be > 0, got {self.robust_scale}")


@dataclass(frozen=True)
class View:
    """One camera's event image at one level.

    Attributes:
        image: (h, w) float32 event image E.
        camera: the pinhole of that image (the level's intrinsics).
        T_view_cur: (4, 4) pose of the tracked (current, left) camera in this view's frame.
    """

    image: np.ndarray
    camera: PinholeCamera
    T_view_cur: np.ndarray = field(default_factory=lambda: np.eye(4))


@dataclass
class AlignResult:
    """Outcome of :func:`align`.

    Attributes:
        T_cr: (4, 4) final reference -> current pose.
        cost, initial_cost: mean robust cost per residual at the end / at the start of the last stage.
        empty_cost: the mean robust cost of an empty event image (Σ ρ(-M_q)), the reference for ratios.
        iterations: LM iterations over all stages (accepted and rejected).
        num_residuals: residuals of the last stage (keypoints x views).
        inliers: residuals with |r| < inlier_threshold among those inside their image.
        visible: fraction of residuals whose keypoint projects inside its image.
        overlap: Σ M·E / Σ M² over the last stage's keypoints (1 = the events explain the template).
        correlation: Pearson correlation of M(q) and E at the warped keypoints (about 0 for events that
            have nothing to do with the map, e.g. uniform noise, where the overlap can still be high).
        hessian: (6, 6) weighted GN matrix at the end (for conditioning checks).
        converged: the last stage stopped on a tolerance rather than on its iteration cap.
        finite: every number stayed finite.
    """

    T_cr: np.ndarray
    cost: float
    initial_cost: float
    empty_cost: float
    iterations: int
    num_residuals: int
    inliers: int
    visible: float
    overlap: float
    correlation: float
    hessian: np.ndarray
    converged: bool
    finite: bool


@numba.njit(nogil=True, cache=True)
def _sample(points, R, t, fx, fy, cx, cy, image, values, inside):
    h, w = image.shape
    for i in range(points.shape[0]):
        X = R[0, 0] * points[i, 0] + R[0, 1] * points[i, 1] + R[0, 2] * points[i, 2] + t[0]
        Y = R[1, 0] * points[i, 0] + R[1, 1] * points[i, 1] + R[1, 2] * points[i, 2] + t[1]
        Z = R[2, 0] * points[i, 0] + R[2, 1] * points[i, 1] + R[2, 2] * points[i, 2] + t[2]
        values[i] = 0.0
        inside[i] = False
        if not Z > 1e-6:
            continue
        u = fx * X / Z + cx
        v = fy * Y / Z + cy
        if not (u >= 0.0 and v >= 0.0 and u <= w - 1 and v <= h - 1):
            continue
        inside[i] = True
        x0 = min(int(np.floor(u)), w - 2) if w > 1 else 0
        y0 = min(int(np.floor(v)), h - 2) if h > 1 else 0
        ax = u - x0
        ay = v - y0
        x1 = min(x0 + 1, w - 1)
        y1 = min(y0 + 1, h - 1)
        values[i] = (1.0 - ay) * ((1.0 - ax) * image[y0, x0] + ax * image[y0, x1]) + ay * (
            (1.0 - ax) * image[y1, x0] + ax * image[y1, x1]
        )


def sample_warped(
    points: np.ndarray, T: np.ndarray, camera: PinholeCamera, image: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples (K,) of ``image`` at ``π(T · points)`` and whether each lies inside (K,) bool.

    Points behind the camera or outside the image sample 0.
    """
    values = np.empty(len(points))
    inside = np.empty(len(points), np.bool_)
    if len(points):
        _sample(
            np.ascontiguousarray(points, np.float64),
            np.ascontiguousarray(T[:3, :3]),
            np.ascontiguousarray(T[:3, 3]),
            camera.fx,
            camera.fy,
            camera.cx,
            camera.cy,
            np.ascontiguousarray(image, np.float32),
            values,
            inside,
        )
    return values, inside


_ROBUST_CODE = {"none": 0, "huber": 1, "tukey": 2}


@numba.njit(nogil=True, cache=True, fastmath=True)
def _residuals(
    points, M, R, t, fx, fy, cx, cy, image, robust, k, gate, inlier_thr, skip_outside, r, w, stats
):
    """Warp, sample, residual, robust loss and weight of every keypoint in one view: writes r (K,) and
    w (K,) (0 for skipped keypoints) and adds to stats = [Σρ, #inside, #inliers, Σ M·E, Σ M², Σ M, Σ E,
    Σ E²]. The Gauss-Newton sums come from :func:`_accumulate`, only for poses the LM keeps.

    ``fastmath`` (one reciprocal of Z, reassociated sums: 18 % faster, results ~1e-16 apart) assumes
    finite inputs: template points and images are, and :func:`_cost_views` refuses non-finite poses.
    Serial on purpose: a prange version gained 15 % alone but thrashed against OpenCV's threads
    inside the tracker (6x slower frames) on the 2 shared cores this was tuned on.
    """
    h, wd = image.shape
    rho_gate = 0.0
    if robust == 0:
        rho_gate = 0.5 * gate * gate
    elif robust == 1:
        rho_gate = 0.5 * gate * gate if gate <= k else k * (gate - 0.5 * k)
    else:
        rho_gate = k * k / 6.0
        if gate < k:
            q = 1.0 - (gate / k) ** 2
            rho_gate = k * k / 6.0 * (1.0 - q * q * q)
    for i in range(points.shape[0]):
        X = R[0, 0] * points[i, 0] + R[0, 1] * points[i, 1] + R[0, 2] * points[i, 2] + t[0]
        Y = R[1, 0] * points[i, 0] + R[1, 1] * points[i, 1] + R[1, 2] * points[i, 2] + t[1]
        Z = R[2, 0] * points[i, 0] + R[2, 1] * points[i, 1] + R[2, 2] * points[i, 2] + t[2]
        e = 0.0
        inside = False
        if Z > 1e-6:
            u = fx * X / Z + cx
            v = fy * Y / Z + cy
            if u >= 0.0 and v >= 0.0 and u <= wd - 1 and v <= h - 1:
                inside = True
                x0 = min(int(np.floor(u)), max(wd - 2, 0))
                y0 = min(int(np.floor(v)), max(h - 2, 0))
                x1 = min(x0 + 1, wd - 1)
                y1 = min(y0 + 1, h - 1)
                ax = u - x0
                ay = v - y0
                e = (1.0 - ay) * ((1.0 - ax) * image[y0, x0] + ax * image[y0, x1]) + ay * (
                    (1.0 - ax) * image[y1, x0] + ax * image[y1, x1]
                )
        if not inside and skip_outside:
            r[i] = 0.0
            w[i] = 0.0
            continue  # outside the view: no information (zero-filling would pull keypoints inwards)
        res = e - M[i]
        a = abs(res)
        if res >= gate:
            rho = rho_gate
            wt = 0.0
        elif robust == 0:
            rho = 0.5 * res * res
            wt = 1.0
        elif robust == 1:
            if a <= k:
                rho = 0.5 * res * res
                wt = 1.0
            else:
                rho = k * (a - 0.5 * k)
                wt = k / a
        else:
            if a <= k:
                q = 1.0 - (res / k) ** 2
                rho = k * k / 6.0 * (1.0 - q * q * q)
                wt = q * q
            else:
                rho = k * k / 6.0
                wt = 0.0
        r[i] = res
        w[i] = wt
        stats[0] += rho
        if inside:
            stats[1] += 1.0
            if a < inlier_thr:
                stats[2] += 1.0
        stats[3] += M[i] * e
        stats[4] += M[i] * M[i]
        stats[5] += M[i]
        stats[6] += e
        stats[7] += e * e


@numba.njit(nogil=True, cache=True)
def _accumulate(J, r, w, H, g):
    """H = Σ w J Jᵀ (6, 6) and g = Σ w r J (6,) over the views' residuals r, w (V, K) with the keypoint
    Jacobians J (K, 6) (IC-LK: the same for every view); overwrites H and g."""
    H[:] = 0.0
    g[:] = 0.0
    for view in range(r.shape[0]):
        for i in range(r.shape[1]):
            wt = w[view, i]
            if wt > 0.0:
                for p in range(6):
                    jw = J[i, p] * wt
                    g[p] += jw * r[view, i]
                    for q2 in range(p, 6):
                        H[p, q2] += jw * J[i, q2]
    for p in range(6):
        for q2 in range(p):
            H[p, q2] = H[q2, p]


@numba.njit(nogil=True, cache=True)
def _cost_views(
    T_cr, points, M, images, T_view_cur, cam, robust, k, gate, inlier_thr, skip_outside, r, w, stats
):
    """:func:`_residuals` over the views (V, h, w) at ``T_cr`` (views at ``T_view_cur[v] @ T_cr``) into
    r, w (V, K); stats is overwritten. Returns (mean robust cost, correlation of M and E); the cost is
    infinite at a non-finite pose."""
    stats[:] = 0.0
    if not np.all(np.isfinite(T_cr)):
        r[:] = 0.0
        w[:] = 0.0
        return np.inf, 0.0
    for view in range(images.shape[0]):
        T = _matmul4(T_view_cur[view], T_cr)
        _residuals(
            points, M, np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]), cam[0], cam[1],
            cam[2], cam[3], images[view], robust, k, gate, inlier_thr, skip_outside, r[view], w[view], stats,
        )  # fmt: skip
    n = max(stats[1], 1.0) if skip_outside else max(points.shape[0] * images.shape[0], 1)
    m_mean, e_mean = stats[5] / n, stats[6] / n
    cov = stats[3] / n - m_mean * e_mean
    var = (stats[4] / n - m_mean**2) * (stats[7] / n - e_mean**2)
    corr = cov / np.sqrt(var) if var > 1e-18 else 0.0
    return stats[0] / n, corr


@numba.njit(nogil=True, cache=True)
def _matmul4(A, B):
    out = np.zeros((4, 4))
    for i in range(4):
        for j in range(4):
            acc = 0.0
            for m in range(4):
                acc += A[i, m] * B[m, j]
            out[i, j] = acc
    return out


@numba.njit(nogil=True, cache=True)
def _solve(A, b, x):
    """x = A^-1 b for a small square A by Gaussian elimination with partial pivoting (A, b untouched);
    False when A is singular or anything is non-finite."""
    n = b.shape[0]
    a = A.copy()
    y = b.copy()
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(a[r, c]) > abs(a[p, c]):
                p = r
        if not abs(a[p, c]) > 0.0 or not np.isfinite(a[p, c]):
            return False
        if p != c:
            for j in range(n):
                a[c, j], a[p, j] = a[p, j], a[c, j]
            y[c], y[p] = y[p], y[c]
        for r in range(c + 1, n):
            f = a[r, c] / a[c, c]
            for j in range(c, n):
                a[r, j] -= f * a[c, j]
            y[r] -= f * y[c]
    for c in range(n - 1, -1, -1):
        acc = y[c]
        for j in range(c + 1, n):
            acc -= a[c, j] * x[j]
        x[c] = acc / a[c, c]
    return np.all(np.isfinite(x))


@numba.njit(nogil=True, cache=True)
def _prior_cost(T, T_prior_inv, Lam, use_prior, d):
    """½ dᵀ Λ d with d = log(T_prior^-1 T) written to ``d`` (zero without a prior)."""
    if not use_prior:
        d[:] = 0.0
        return 0.0
    d[:] = log_se3_fast(_matmul4(T_prior_inv, T))
    return 0.5 * (d @ (Lam @ d))


@numba.njit(nogil=True, cache=True)
def _lm_stage(
    points, M, J, images, T_view_cur, cam, robust, k, gate, inlier_thr, skip_outside, T_init, max_iterations,
    lambda_init, lambda_max, step_tol_rad, step_tol_rel, cost_tol, rejected_tol_rad, rejected_tol_rel,
    median_depth_m, use_prior, T_prior, Lam, H, g, stats,
):  # fmt: skip
    """One stage of Levenberg-Marquardt from ``T_init`` (see :func:`align`).

    Returns (T_cr (4, 4), cost, initial cost, correlation, iterations, converged, finite); H, g and
    stats hold the evaluation at the returned pose.
    """
    n_res = points.shape[0] * images.shape[0]
    T_prior_inv = inverse_fast(T_prior)
    T = T_init.copy()
    shape = (images.shape[0], points.shape[0])
    r, w, r_new, w_new = np.empty(shape), np.empty(shape), np.empty(shape), np.empty(shape)
    cost, corr = _cost_views(
        T, points, M, images, T_view_cur, cam, robust, k, gate, inlier_thr, skip_outside, r, w, stats
    )
    _accumulate(J, r, w, H, g)
    d = np.zeros(6)
    total = cost * n_res + _prior_cost(T, T_prior_inv, Lam, use_prior, d)
    initial_cost = cost
    stats_new, d_new = np.empty(8), np.empty(6)
    A, b, delta = np.empty((6, 6)), np.empty(6), np.empty(6)
    lam = lambda_init
    iterations = 0
    converged = False
    for _ in range(max_iterations):
        iterations += 1
        for i in range(6):
            for j in range(6):
                A[i, j] = H[i, j] + (Lam[i, j] if use_prior else 0.0)
            A[i, i] += lam * (H[i, i] + 1e-12)
            # linearised prior: T_pred exp(d) exp(-δ) ≈ T_pred exp(d - δ)
            b[i] = g[i] + ((Lam[i] @ d) if use_prior else 0.0)
        if not _solve(A, b, delta):
            return T, cost, initial_cost, corr, iterations, converged, False
        T_new = _matmul4(T, exp_se3_fast(-delta))
        cost_new, corr_new = _cost_views(
            T_new, points, M, images, T_view_cur, cam, robust, k, gate, inlier_thr, skip_outside, r_new,
            w_new, stats_new,
        )  # fmt: skip
        total_new = cost_new * n_res + _prior_cost(T_new, T_prior_inv, Lam, use_prior, d_new)
        step_rad = np.sqrt(delta[3] ** 2 + delta[4] ** 2 + delta[5] ** 2)
        step_rel = np.sqrt(delta[0] ** 2 + delta[1] ** 2 + delta[2] ** 2) / median_depth_m
        if total_new < total:
            small_step = step_rad < step_tol_rad and step_rel < step_tol_rel
            small_decrease = (total - total_new) < cost_tol * total
            T, cost, corr, total = T_new, cost_new, corr_new, total_new
            r, w, r_new, w_new = r_new, w_new, r, w
            stats[:], d[:] = stats_new, d_new
            _accumulate(J, r, w, H, g)  # only kept poses need H and g: most trial steps are rejected
            lam = max(lam / 3.0, 1e-9)
            if small_step or small_decrease:
                converged = True
                break
        else:
            lam *= 5.0
            small_step = step_rad < rejected_tol_rad and step_rel < rejected_tol_rel
            if small_step or lam > lambda_max:
                converged = True  # no descent direction left at the cost's resolution: a minimum
                break
    return T, cost, initial_cost, corr, iterations, converged, np.all(np.isfinite(T))


@dataclass
class _Eval:
    cost: float
    H: np.ndarray
    g: np.ndarray
    inside: int
    inliers: int
    me: float
    mm: float
    correlation: float


class _Problem:
    """Residuals of one stage: a template against one or more views (their images share one shape)."""

    def __init__(self, template: Template, views: list[View], config: AlignConfig):
        self.c = config
        self.n = template.num_keypoints * len(views)
        self.points = np.ascontiguousarray(template.points, np.float64)
        self.M = np.ascontiguousarray(template.values, np.float64)
        self.J = np.ascontiguousarray(template.jacobians, np.float64).reshape(-1, 6)
        self.images = np.ascontiguousarray(np.stack([v.image for v in views]), np.float32)
        self.T_view_cur = np.ascontiguousarray(np.stack([v.T_view_cur for v in views]), np.float64)
        cam = views[0].camera
        self.cam = np.array([cam.fx, cam.fy, cam.cx, cam.cy])
        self.gate = np.inf if config.residual_gate is None else float(config.residual_gate)
        self.robust = _ROBUST_CODE[config.robust]

    def _kernel_args(self) -> tuple:
        c = self.c
        return (
            self.points, self.M, self.J, self.images, self.T_view_cur, self.cam, self.robust, c.robust_scale,
            self.gate, c.inlier_threshold, c.skip_outside,
        )  # fmt: skip

    def evaluate(self, T_cr: np.ndarray) -> _Eval:
        H, g, stats = np.zeros((6, 6)), np.zeros(6), np.zeros(8)
        r = np.empty((len(self.images), len(self.points)))
        w = np.empty_like(r)
        T = np.ascontiguousarray(T_cr, np.float64)
        points, M, J, *rest = self._kernel_args()
        cost, corr = _cost_views(T, points, M, *rest, r, w, stats)
        _accumulate(J, r, w, H, g)
        return _Eval(cost, H, g, int(stats[1]), int(stats[2]), stats[3], stats[4], float(corr))

    def empty_cost(self) -> float:
        r = -np.tile(self.M, len(self.images))
        gate = None if self.c.residual_gate is None else self.c.residual_gate
        return float(np.mean(robust_loss(r, self.c.robust, self.c.robust_scale, gate))) if len(r) else 0.0


def stage_cost(
    template: Template, views: list[View], T_cr: np.ndarray, config: AlignConfig
) -> tuple[float, int]:
    """Mean robust cost of one stage's residuals at ``T_cr`` without iterating, and the number of
    residuals inside their view."""
    ev = _Problem(template, views, config).evaluate(np.asarray(T_cr, np.float64))
    return ev.cost, ev.inside


@numba.njit(nogil=True, cache=True)
def inverse_fast(T: np.ndarray) -> np.ndarray:
    """Rigid inverse of one (4, 4) pose, unchecked."""
    out = np.eye(4)
    for i in range(3):
        for j in range(3):
            out[i, j] = T[j, i]
        out[i, 3] = -(T[0, i] * T[0, 3] + T[1, i] * T[1, 3] + T[2, i] * T[2, 3])
    return out


@numba.njit(nogil=True, cache=True)
def _hat(phi: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])


@numba.njit(nogil=True, cache=True)
def log_se3_fast(T: np.ndarray) -> np.ndarray:
    """log of one (4, 4) pose away from rotations of π (the unchecked path of geometry.log_se3)."""
    c = min(1.0, max(-1.0, 0.5 * (T[0, 0] + T[1, 1] + T[2, 2] - 1.0)))
    th = math.acos(c)
    f = th / math.sin(th) if th > 1e-6 else 1.0 + th * th / 6.0
    phi = 0.5 * f * np.array([T[2, 1] - T[1, 2], T[0, 2] - T[2, 0], T[1, 0] - T[0, 1]])
    W = _hat(phi)
    if th > 1e-6:
        k = (1.0 - th * math.sin(th) / (2.0 * (1.0 - math.cos(th)))) / (th * th)
    else:
        k = 1.0 / 12.0
    V_inv = np.eye(3) - 0.5 * W + k * (W @ W)
    out = np.empty(6)
    out[:3] = V_inv @ np.ascontiguousarray(T[:3, 3])
    out[3:] = phi
    return out


@numba.njit(nogil=True, cache=True)
def exp_se3_fast(xi: np.ndarray) -> np.ndarray:
    """exp of one twist (6,) = (rho, phi) as a (4, 4) pose; the unchecked scalar path of geometry.exp_se3."""
    phi = np.ascontiguousarray(xi[3:])
    th2 = phi[0] ** 2 + phi[1] ** 2 + phi[2] ** 2
    W = _hat(phi)
    W2 = W @ W
    if th2 < 1e-12:
        a, b, c = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = math.sqrt(th2)
        a, b, c = math.sin(th) / th, (1.0 - math.cos(th)) / th2, (th - math.sin(th)) / (th2 * th)
    T = np.eye(4)
    T[:3, :3] += a * W + b * W2
    T[:3, 3] = (np.eye(3) + b * W + c * W2) @ np.ascontiguousarray(xi[:3])
    return T


def align(
    templates: list[Template],
    views_per_stage: list[list[View]],
    T_cr_init: np.ndarray,
    config: AlignConfig,
    median_depth_m: float,
    prior: tuple[np.ndarray, np.ndarray] | None = None,
) -> AlignResult:
    """Run the coarse-to-fine LM alignment.

    Args:
        templates: one template per stage (its σ matching the stage).
        views_per_stage: the event image(s) of each stage (left first; more for stereo).
        T_cr_init: (4, 4) initial reference -> current pose (the prediction).
        median_depth_m: scales the translation tolerance.
        prior: optional ``(T_cr_pred (4, 4), Λ (6, 6))``: adds ``½ dᵀ Λ d`` with
            ``d = log(T_cr_pred^-1 T_cr)`` to the summed robust cost (a motion prior; Λ in cost units).
    """
    T = np.array(T_cr_init, dtype=np.float64)
    use_prior = prior is not None
    T_prior = np.ascontiguousarray(prior[0], np.float64) if use_prior else np.eye(4)
    Lam = np.ascontiguousarray(prior[1], np.float64) if use_prior else np.zeros((6, 6))
    iterations = 0
    H, g, stats = np.zeros((6, 6)), np.zeros(6), np.zeros(8)
    for template, views, stage in zip(templates, views_per_stage, config.stages, strict=True):
        problem = _Problem(template, views, config)
        T, cost, initial_cost, corr, its, converged, finite = _lm_stage(
            *problem._kernel_args(), T, stage.max_iterations, config.lambda_init, config.lambda_max,
            config.step_tol_rad, config.step_tol_rel, config.cost_tol, config.rejected_step_tol_rad,
            config.rejected_step_tol_rel, float(median_depth_m), use_prior, T_prior, Lam, H, g, stats,
        )  # fmt: skip
        iterations += its
        if not finite:
            break
    return AlignResult(
        T_cr=T,
        cost=cost,
        initial_cost=initial_cost,
        empty_cost=problem.empty_cost(),
        iterations=iterations,
        num_residuals=problem.n,
        inliers=int(stats[2]),
        visible=stats[1] / max(problem.n, 1),
        overlap=stats[3] / max(stats[4], 1e-12),
        correlation=float(corr),
        hessian=H.copy(),
        converged=bool(converged),
        finite=bool(finite) and bool(np.all(np.isfinite(T))),
    )
