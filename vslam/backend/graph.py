"""Factor-graph building blocks: variable keys, noise models and factors, iSAM2 parameters.

Keyframe poses are `world_from_cam` Pose3 variables X(k), with k the caller's keyframe id.
Landmarks are Point3 variables in the world frame: L(id) first, then M(n) with n never reused
when a landmark that left the graph (dropped by the outlier test, or marginalised out of a
fixed-lag window) is seen again (see `LandmarkKeys`).
"""

from __future__ import annotations

import math
import re

import gtsam
import numpy as np
from gtsam.symbol_shorthand import M, X
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from vslam.backend.config import BackendConfig
from vslam.geometry.camera import PinholeCamera, StereoCamera
from vslam.geometry.gtsam_adapter import cal3_s2, cal3_s2_stereo, pose3_from_matrix
from vslam.types import FloatArray

MEASUREMENT_FACTORS = (gtsam.GenericStereoFactor3D, gtsam.GenericProjectionFactorCal3_S2)
_POSE_CHR = ord("x")
# Landmark ids are GTSAM symbol indices: 56 bits.
MAX_LANDMARK_ID = 1 << 56
_FIRST_CHR = ord("l")  # a landmark's first variable; "m" for the later ones
# A GTSAM symbol key is (character << 56) | index: decoded here with integer arithmetic, which is
# several times cheaper than a gtsam.Symbol per key on the paths that test every measurement.
_CHR_SHIFT = 56
_INDEX_MASK = MAX_LANDMARK_ID - 1


def is_pose_key(key: int) -> bool:
    """Whether `key` is a keyframe pose X(k)."""
    return key >> _CHR_SHIFT == _POSE_CHR


def keyframe_of(key: int) -> int:
    """The keyframe id k of a pose key X(k)."""
    return key & _INDEX_MASK


class LandmarkKeys:
    """Collision-free landmark variable keys.

    A landmark's first variable is L(id); `renew` gives it a new one, M(n), from a counter that
    is never reused. The two symbols cannot collide, so a stale variable (removed from the
    solver, or marginalised) is never mistaken for a live one. First variables keep the ids'
    order, which is the order iSAM2's ordering breaks ties in.
    """

    def __init__(self) -> None:
        self._renewed: dict[int, int] = {}  # landmark id -> current M key
        self._id_of_renewed: dict[int, int] = {}
        self._generation: dict[int, int] = {}
        self._next = 0

    def key(self, landmark_id: int) -> int:
        """The current variable key of `landmark_id` (ids are >= 0)."""
        renewed = self._renewed.get(landmark_id)
        return _FIRST_CHR << _CHR_SHIFT | landmark_id if renewed is None else renewed

    def renew(self, landmark_id: int) -> int:
        """Retire the landmark's current variable and return a new key for it."""
        old = self._renewed.get(landmark_id)
        if old is not None:
            del self._id_of_renewed[old]
        key = M(self._next)
        self._next += 1
        self._renewed[landmark_id] = key
        self._id_of_renewed[key] = landmark_id
        self._generation[landmark_id] = self._generation.get(landmark_id, 0) + 1
        return key

    def generation(self, landmark_id: int) -> int:
        """How many variables the landmark had before its current one."""
        return self._generation.get(landmark_id, 0)

    def landmark_id(self, key: int) -> int | None:
        """The landmark whose current variable is `key`; None for a retired or unknown key."""
        if key >> _CHR_SHIFT == _FIRST_CHR:
            lid = key & _INDEX_MASK
            return None if lid in self._renewed else lid
        return self._id_of_renewed.get(key)


class Factors:
    """The back end's factor and noise-model constructors, from one configuration.

    Measurements: `StereoPoint2(uL, uR, v)` and (u, v) pixels; odometry: `prev_from_cam`.
    """

    def __init__(self, camera: StereoCamera | PinholeCamera, config: BackendConfig):
        self.config = config
        stereo = camera if isinstance(camera, StereoCamera) else None
        self.pinhole = camera.left if stereo is not None else camera
        self.K_stereo = cal3_s2_stereo(stereo) if stereo is not None else None
        self.K_mono = cal3_s2(self.pinhole)
        self.stereo_noise = self.robust(gtsam.noiseModel.Isotropic.Sigma(3, config.pixel_sigma))
        self.mono_noise = self.robust(gtsam.noiseModel.Isotropic.Sigma(2, config.pixel_sigma))

    def robust(self, base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        """`base` wrapped in the configured robust kernel (or `base` for 'none')."""
        cfg = self.config
        kernels = {
            "huber": gtsam.noiseModel.mEstimator.Huber,
            "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
            "tukey": gtsam.noiseModel.mEstimator.Tukey,
        }
        if cfg.robust == "none":
            return base
        return gtsam.noiseModel.Robust.Create(kernels[cfg.robust].Create(cfg.robust_k), base)

    def odometry_noise(self, scale: float = 1.0) -> gtsam.noiseModel.Base:
        """Diagonal noise of an odometry tie: `scale` times the configured sigmas (rad, m)."""
        cfg = self.config
        sigmas = np.array([cfg.odometry_rot_sigma] * 3 + [cfg.odometry_trans_sigma] * 3)
        return gtsam.noiseModel.Diagonal.Sigmas(scale * sigmas)

    def stereo(self, kf_id: int, point_key: int, z: FloatArray) -> gtsam.GenericStereoFactor3D:
        """Stereo factor of keyframe `kf_id` on `point_key` for z = (uL, uR, v) pixels."""
        return gtsam.GenericStereoFactor3D(
            gtsam.StereoPoint2(*z), self.stereo_noise, X(kf_id), point_key, self.K_stereo
        )

    def mono(self, kf_id: int, point_key: int, uv: FloatArray) -> gtsam.NonlinearFactor:
        """Projection factor of keyframe `kf_id` on `point_key` for (u, v) pixels."""
        return gtsam.GenericProjectionFactorCal3_S2(
            np.array(uv, dtype=np.float64), self.mono_noise, X(kf_id), point_key, self.K_mono
        )

    def gauge_prior(self, kf_id: int, world_from_cam: FloatArray) -> gtsam.PriorFactorPose3:
        """The prior that fixes the map's frame at the first keyframe."""
        cfg = self.config
        sigmas = np.array([cfg.prior_rot_sigma] * 3 + [cfg.prior_trans_sigma] * 3)
        return gtsam.PriorFactorPose3(
            X(kf_id), pose3_from_matrix(world_from_cam), gtsam.noiseModel.Diagonal.Sigmas(sigmas)
        )

    def odometry(
        self, prev_key: int, key: int, prev_from_cam: gtsam.Pose3, robust: bool = False
    ) -> gtsam.BetweenFactorPose3:
        """BetweenFactorPose3 tying pose `key` to `prev_key` at `prev_from_cam`.

        `robust` wraps it in the measurements' kernel: a caller's odometry can be wrong, and a
        Gaussian one 100 m off would outweigh every (kernel-bounded) measurement of the pose.
        The back end's own ties (at the current estimate) stay Gaussian."""
        noise = self.odometry_noise()
        return gtsam.BetweenFactorPose3(
            prev_key, key, prev_from_cam, self.robust(noise) if robust else noise
        )

    def scale_range(self, first_kf: int, kf_id: int, distance: float) -> gtsam.RangeFactorPose3:
        """Monocular scale: the distance (m, or map units) between two keyframe centres."""
        noise = gtsam.noiseModel.Isotropic.Sigma(1, self.config.scale_prior_sigma)
        return gtsam.RangeFactorPose3(X(first_kf), X(kf_id), distance, noise)


def isam2_params(config: BackendConfig, relinearize_skip: int, qr: bool) -> gtsam.ISAM2Params:
    """ISAM2Params from the configuration (`qr` picks QR over Cholesky)."""
    params = gtsam.ISAM2Params()
    if config.relinearize_threshold is not None:
        params.setRelinearizeThreshold(config.relinearize_threshold)
    else:
        # Per variable type (the first character of the key), per tangent dimension.
        thresholds = gtsam.ISAM2ThresholdMap()
        pose = [config.relinearize_rotation] * 3 + [config.relinearize_translation] * 3
        thresholds.insert(("x", np.array(pose)))
        for landmark_chr in ("l", "m"):  # first and later landmark variables
            thresholds.insert((landmark_chr, np.full(3, config.relinearize_landmark)))
        params.setRelinearizeThreshold(thresholds)
    params.relinearizeSkip = relinearize_skip
    params.setFactorization("QR" if qr else "CHOLESKY")
    if config.optimizer == "dogleg":
        params.setOptimizationParams(gtsam.ISAM2DoglegParams())
    else:
        params.setOptimizationParams(gtsam.ISAM2GaussNewtonParams())
    params.evaluateNonlinearError = config.evaluate_error
    # Reuse the slots of removed factors (fixed-lag marginalisation and outlier culling remove
    # factors); otherwise the factor array, and the work that scans it, grows without bound.
    params.findUnusedFactorSlots = True
    params.enablePartialRelinearizationCheck = config.partial_relinearization_check
    return params


def values_of(keys: set[int], theta: gtsam.Values, values: gtsam.Values) -> gtsam.Values:
    """The poses and points of `keys`, from `theta` where it has them, else from `values`."""
    out = gtsam.Values()
    for key in keys:
        src = theta if theta.exists(key) else values
        if is_pose_key(key):
            out.insert(key, src.atPose3(key))
        else:
            out.insert(key, src.atPoint3(key))
    return out


def spread_deg(directions: FloatArray) -> float:
    """Largest angle (degrees) between any two of the (V, 3) directions."""
    unit = directions / (np.linalg.norm(directions, axis=1, keepdims=True) + 1e-12)
    return math.degrees(math.acos(float(np.clip((unit @ unit.T).min(), -1.0, 1.0))))


# GTSAM 4.3's Python bindings register no exception types: IndeterminateSystemException (named
# IndeterminantLinearSystemException in older releases) reaches Python as a plain RuntimeError,
# and the variable it names (`nearbyVariable()` in C++) only in its text. This is the one place
# that reads that text. The text must equal, in full, what GTSAM 4.3's
# `IndeterminateSystemException::what()` writes (gtsam/linear/linearExceptions.cpp): a message
# that merely mentions a variable (a missing or duplicate key, a wrong type) is no numerical
# failure. The format is GTSAM's and may change with any minor release, hence
# `gtsam>=4.3.0,<4.4` in pyproject.toml; tests/test_solver_errors.py checks it against the
# installed GTSAM.
_INDETERMINATE_TEXT = (
    "\nIndeterminate linear system detected while working near variable\n"
    "{key} (Symbol: {symbol}).\n"
    "\n"
    "Thrown when a linear system is ill-posed.  The most common cause for this\n"
    "error is having underconstrained variables, but the exception is also raised\n"
    "for nearly indeterminate systems that are too poorly conditioned to solve\n"
    "reliably.  See the GTSAM Doxygen documentation for\n"
    "gtsam::IndeterminateSystemException and the user\n"
    "guide at\n"
    "https://github.com/borglab/gtsam/blob/develop/gtsam/linear/doc/IndeterminateSystemException.ipynb\n"
    "for more information."
)
_INDETERMINATE_KEY_RE = re.compile(
    r"\A\nIndeterminate linear system detected while working near variable\n(\d+) "
)


def indeterminate_variable(exc: BaseException) -> int | None:
    """If `exc` is GTSAM's IndeterminateSystemException, the key of the variable it was detected
    near (`nearbyVariable()`); None for any other exception, GTSAM's or not."""
    if type(exc) is not RuntimeError:
        return None
    text = str(exc)
    match = _INDETERMINATE_KEY_RE.match(text)
    if match is None:
        return None
    key = int(match.group(1))
    symbol = gtsam.DefaultKeyFormatter(key)
    if text != _INDETERMINATE_TEXT.format(key=key, symbol=symbol):
        return None
    return key


def loose_keyframes(
    factors: list[gtsam.NonlinearFactor], keyframes: list[int], min_shared: int
) -> list[tuple[int, int]]:
    """Groups of keyframes that `factors` leave without a link to the gauge, and where to tie
    each: a list of (first keyframe of the group, keyframe to tie it to).

    Two keyframes are linked when they share at least `min_shared` landmarks or a factor
    (odometry, prior, marginal); priors and fixed-lag marginals anchor the keyframes they hold.
    A group is tied to the last anchored keyframe before it (else the first one after it); the
    groups after it may then use it. Empty when nothing is anchored at all.

    Args:
        factors: the factor graph's factors.
        keyframes: (K,) keyframe ids in the graph, in the order they were added.
        min_shared: landmarks two keyframes must share to be linked.
    """
    kf_index = {X(k): i for i, k in enumerate(keyframes)}
    n = len(kf_index)
    lm_index: dict[int, int] = {}
    rows: list[int] = []
    cols: list[int] = []
    links: list[tuple[int, int]] = []
    anchored: set[int] = set()
    for factor in factors:
        keys = factor.keys()
        poses = [kf_index[k] for k in keys if k in kf_index]
        if not poses:
            continue
        if isinstance(factor, MEASUREMENT_FACTORS):
            rows.append(poses[0])
            cols.append(lm_index.setdefault(keys[1], len(lm_index)))
            continue
        links.extend((poses[0], p) for p in poses[1:])
        if not isinstance(factor, gtsam.BetweenFactorPose3):
            anchored.update(poses)  # the gauge prior, or a marginal of the past
    if n == 0 or not anchored:
        return []
    incidence = coo_matrix(
        (np.ones(len(rows)), (np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64))),
        shape=(n, len(lm_index)),
    ).tocsr()
    shared = (incidence @ incidence.T).tocoo()
    keep = (shared.data >= min_shared) & (shared.row != shared.col)
    a = np.concatenate([shared.row[keep], [i for i, _ in links]]).astype(np.int64)
    b = np.concatenate([shared.col[keep], [j for _, j in links]]).astype(np.int64)
    _, label = connected_components(
        coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False
    )
    good = {int(label[i]) for i in anchored}
    ties = []
    for pos, k in enumerate(keyframes):
        group = int(label[pos])
        if group in good:
            continue
        before = [j for j in range(pos) if int(label[j]) in good]
        after = [j for j in range(pos + 1, n) if int(label[j]) in good]
        ties.append((k, keyframes[before[-1] if before else after[0]]))
        good.add(group)
    return ties


def pose_groups(
    in_graph: set[int],
    kfs: tuple[int, ...],
    covisible: set[int],
    present: set[int] | None = None,
) -> gtsam.KeyGroupMap:
    """Order the active poses last in iSAM2's elimination: the new keyframes and the
    keyframes covisible with them (they share a landmark).

    iSAM2's default ordering puts every key touched by the new factors last; with a thousand
    landmarks observed per keyframe that makes one dense root clique of all of them.
    Constraining the active poses after everything else (group 1) is the Schur-complement
    order bundle adjustment wants: the landmarks they observe are eliminated first, and the
    poses sit at the root of the Bayes tree, where the next keyframe's factors land. Older
    poses stay in group 0 with the landmarks, where COLAMD orders them by degree. Only groups
    0 and 1 are used: CCOLAMD needs every group number below the number of variables it
    orders, and an update can involve just two.

    Args:
        in_graph: keyframes already in the solver.
        kfs: keyframes added in this update.
        covisible: keyframes sharing a landmark with them.
        present: if given, only keys in this set are constrained (a rebuilt graph).
    """
    groups = gtsam.KeyGroupMap()
    for k in covisible.union(kfs):
        key = X(k)
        if (k in in_graph or k in kfs) and (present is None or key in present):
            groups.insert2(key, 1)
    return groups
