"""The skill model f_theta(t) = p: a Gaussian mixture over (time, pose) and its regression.

Representation (why it is continuous over the demonstrated range):
- pose = tool0 position (m) and orientation as a rotation vector *relative to a reference
  orientation* R_ref, the chordal mean of the demonstrated orientations: r = log(R_ref^T R).
  The demonstrations stay well within pi of R_ref, where log is smooth and unique, so the
  mixture never sees the 2pi jumps that absolute rotation vectors have near pi.
- time = phase in [0, 1] (step / demonstration length) times `time_scale`, the spatial
  range of the demonstrations (m), so time and position weigh alike in the mixture's
  covariances.

Fitting: scikit-learn's GaussianMixture (full covariances, k-means++ init, `n_init`
restarts, fixed `random_state`, so a seed gives one model). K comes from BIC over
`k_range` unless given.

Regression (GMR): the conditional mean of P(pose | t). Time is one-dimensional, so per
component we precompute the regression vector Sigma_pt / Sigma_tt, 1 / Sigma_tt and the
log-normaliser. Only priors and means change under refinement, so refining never
recomputes them, and a whole time grid is one vectorised (T x K) evaluation with
log-sum-exp responsibilities.

theta = {alpha_k, mu_k}: the priors and the means of the *pose* dimensions (time means
stay fixed, so the refinement cannot reorder the skill in time). Covariances are fixed.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from . import ur5_kinematics as kin
from .errors import CBLError

POSE_DIM = 6


def mean_rotation(R: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of rotation matrices (N, 3, 3): the projection of their average."""
    U, _, Vt = np.linalg.svd(R.mean(0))
    M = U @ Vt
    if np.linalg.det(M) < 0:
        U[:, -1] *= -1
        M = U @ Vt
    return M


@dataclass
class SkillModel:
    priors: np.ndarray  # (K,)
    means: np.ndarray  # (K, 7): [t, x, y, z, r1, r2, r3]
    covariances: np.ndarray  # (K, 7, 7)
    r_ref: np.ndarray  # (3, 3) reference orientation
    time_scale: float
    duration: int  # control steps the skill spans when executed
    task: str = ""

    def __post_init__(self):
        self.priors = np.asarray(self.priors, float)
        self.means = np.asarray(self.means, float)
        self.covariances = np.asarray(self.covariances, float)
        self.r_ref = np.asarray(self.r_ref, float)
        self._check()
        s_tt = self.covariances[:, 0, 0]
        self._inv_tt = 1.0 / s_tt
        self._reg = self.covariances[:, 1:, 0] / s_tt[:, None]  # (K, 6) Sigma_pt / Sigma_tt
        self._log_norm = -0.5 * np.log(2 * np.pi * s_tt)

    @property
    def k(self) -> int:
        return len(self.priors)

    def _check(self):
        k = len(self.priors)
        ok = (self.priors.shape == (k,) and self.means.shape == (k, 7)
              and self.covariances.shape == (k, 7, 7) and self.r_ref.shape == (3, 3))
        if not ok or k == 0:
            raise CBLError("skill model arrays have inconsistent shapes")
        for name in ("priors", "means", "covariances", "r_ref"):
            if not np.isfinite(getattr(self, name)).all():
                raise CBLError(f"skill model {name} hold NaN or infinite values")
        if np.any(self.covariances[:, 0, 0] <= 0) or self.time_scale <= 0 or self.duration < 1:
            raise CBLError("skill model has a non-positive time variance, time scale or duration")

    # ------------------------------------------------------------------ theta
    @property
    def theta(self) -> np.ndarray:
        """Flat theta = [alpha_1..K, mu_1 pose (6), ..., mu_K pose (6)]."""
        return np.concatenate([self.priors, self.means[:, 1:].reshape(-1)])

    def theta_dim(self) -> int:
        return self.k * (1 + POSE_DIM)

    def pose_spread(self) -> np.ndarray:
        """(K, 6): each component's standard deviation of the pose given time, the spread of
        the demonstrations around the skill at that point of the skill."""
        c = self.covariances
        cond = c[:, 1:, 1:] - c[:, 1:, :1] * c[:, :1, 1:] / c[:, :1, :1]
        return np.sqrt(np.clip(np.diagonal(cond, axis1=1, axis2=2), 0.0, None))

    def split_theta(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(priors (..., K), pose means (..., K, 6)) from flat theta (..., K*7)."""
        theta = np.asarray(theta, float)
        return theta[..., :self.k], theta[..., self.k:].reshape(*theta.shape[:-1], self.k, POSE_DIM)

    def join_theta(self, priors: np.ndarray, pose_means: np.ndarray) -> np.ndarray:
        return np.concatenate([priors, pose_means.reshape(*pose_means.shape[:-2], -1)], -1)

    # ------------------------------------------------------------------ regression
    def phase_to_t(self, phase: np.ndarray) -> np.ndarray:
        return np.asarray(phase, float) * self.time_scale

    def _responsibilities(self, phase: np.ndarray, priors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(h, dt), both (T, K): each component's weight at each phase, and the phase's
        time minus the component's time mean."""
        t = self.phase_to_t(np.atleast_1d(phase))
        dt = t[:, None] - self.means[None, :, 0]
        with np.errstate(divide="ignore"):
            logw = np.log(np.maximum(priors, 0.0))[None] + self._log_norm[None] - 0.5 * dt * dt * self._inv_tt[None]
        h = np.exp(logw - logw.max(1, keepdims=True))
        return h / h.sum(1, keepdims=True), dt

    def regress(self, phase: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
        """GMR conditional means in the model's coordinates (T, 6) at phases (T,)."""
        priors, mu_p = (self.priors, self.means[:, 1:]) if theta is None else self.split_theta(theta)
        h, dt = self._responsibilities(phase, priors)
        # sum_k h_k (mu_k + reg_k dt_k) as two (T x K) @ (K x 6) products.
        return h @ mu_p + (h * dt) @ self._reg

    def fit_means(self, phase: np.ndarray, y: np.ndarray, priors: np.ndarray | None = None) -> np.ndarray:
        """(K, 6): the pose means under which GMR (these priors, the model's covariances)
        comes nearest y (T, 6, model coordinates) at the phases (T,), by least squares: GMR
        is linear in the means once the priors are fixed."""
        h, dt = self._responsibilities(phase, self.priors if priors is None else np.asarray(priors, float))
        mu, *_ = np.linalg.lstsq(h, np.asarray(y, float) - (h * dt) @ self._reg, rcond=None)
        return mu

    def to_poses(self, y: np.ndarray) -> np.ndarray:
        """Model coordinates (T, 6) -> tool0 poses (T, 6) in the UR base frame."""
        R = self.r_ref @ kin.axis_angle_to_matrix(y[:, 3:])
        return np.concatenate([y[:, :3], kin.matrix_to_axis_angle(R)], 1)

    def from_poses(self, poses: np.ndarray) -> np.ndarray:
        R = np.swapaxes(self.r_ref, -1, -2) @ kin.axis_angle_to_matrix(poses[:, 3:])
        return np.concatenate([poses[:, :3], kin.matrix_to_axis_angle(R)], 1)

    def trajectory(self, steps: int | None = None, theta: np.ndarray | None = None) -> np.ndarray:
        """tool0 poses (steps, 6) over the whole skill (phases 0..1)."""
        steps = steps or self.duration
        return self.to_poses(self.regress(np.linspace(0.0, 1.0, steps), theta))

    # ------------------------------------------------------------------ storage
    def to_dict(self) -> dict:
        return {"priors": self.priors.tolist(), "means": self.means.tolist(),
                "covariances": self.covariances.tolist(), "r_ref": self.r_ref.tolist(),
                "time_scale": self.time_scale, "duration": self.duration, "task": self.task,
                "format": "cbl-skill-model", "format_version": 1}

    @classmethod
    def from_dict(cls, d: dict) -> "SkillModel":
        if not isinstance(d, dict) or d.get("format") != "cbl-skill-model":
            raise CBLError("not a CBL skill model")
        if d.get("format_version") != 1:
            raise CBLError(f"skill model format version {d.get('format_version')} is not 1")
        try:
            return cls(np.asarray(d["priors"], float), np.asarray(d["means"], float),
                       np.asarray(d["covariances"], float), np.asarray(d["r_ref"], float),
                       float(d["time_scale"]), int(d["duration"]), str(d.get("task", "")))
        except (KeyError, TypeError, ValueError) as e:
            raise CBLError(f"malformed skill model ({e.__class__.__name__}: {e})") from None

    def save(self, path) -> None:
        """One JSON file (human-readable, no pickle)."""
        from .atomic import atomic_write_text

        atomic_write_text(path, json.dumps(self.to_dict()))

    @classmethod
    def load(cls, path) -> "SkillModel":
        try:
            with open(path) as f:
                d = json.load(f)
        except FileNotFoundError:
            raise CBLError(f"skill model {path} not found") from None
        except (ValueError, UnicodeDecodeError, OSError) as e:
            raise CBLError(f"{path} is not a readable skill model ({e.__class__.__name__})") from None
        return cls.from_dict(d)


def fit_skill_model(trajectories: list[np.ndarray], k: int | None = None, k_range=(3, 8),
                    seed: int = 0, n_init: int = 5, duration: int | None = None,
                    task: str = "") -> SkillModel:
    """Fit the mixture to demonstrations: a list of tool0 pose trajectories (T_i, 6)."""
    from sklearn.mixture import GaussianMixture

    if not trajectories:
        raise CBLError("no demonstrations to fit")
    for tr in trajectories:
        if tr.ndim != 2 or tr.shape[1] != 6 or len(tr) < 2 or not np.isfinite(tr).all():
            raise CBLError("each demonstration must be a finite (T >= 2, 6) pose array")
    all_poses = np.concatenate(trajectories)
    r_ref = mean_rotation(kin.axis_angle_to_matrix(all_poses[:, 3:]))
    time_scale = float(np.ptp(all_poses[:, :3], axis=0).max())
    rows = []
    for tr in trajectories:
        phase = np.linspace(0.0, 1.0, len(tr))
        R = r_ref.T @ kin.axis_angle_to_matrix(tr[:, 3:])
        rows.append(np.column_stack([phase * time_scale, tr[:, :3], kin.matrix_to_axis_angle(R)]))
    X = np.concatenate(rows)

    def fit(kk):
        return GaussianMixture(kk, covariance_type="full", n_init=n_init, random_state=seed,
                               reg_covar=1e-6, max_iter=500).fit(X)

    if k is None:
        models = [fit(kk) for kk in range(k_range[0], k_range[1] + 1)]
        gmm = min(models, key=lambda g: g.bic(X))
    else:
        gmm = fit(int(k))
    duration = duration or int(round(np.mean([len(t) for t in trajectories])))
    return SkillModel(gmm.weights_, gmm.means_, gmm.covariances_, r_ref, time_scale, duration, task)


def gmr_reference(model: SkillModel, phase: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
    """A plain, loop-per-query GMR (the textbook formulas with no caching), for tests."""
    priors, mu_p = (model.priors, model.means[:, 1:]) if theta is None else model.split_theta(theta)
    out = []
    for t in model.phase_to_t(np.atleast_1d(phase)):
        w = np.array([priors[k] * np.exp(-0.5 * (t - model.means[k, 0]) ** 2 / model.covariances[k, 0, 0])
                      / np.sqrt(2 * np.pi * model.covariances[k, 0, 0]) for k in range(model.k)])
        w /= w.sum()
        y = sum(w[k] * (mu_p[k] + model.covariances[k, 1:, 0] / model.covariances[k, 0, 0]
                        * (t - model.means[k, 0])) for k in range(model.k))
        out.append(y)
    return np.asarray(out)
