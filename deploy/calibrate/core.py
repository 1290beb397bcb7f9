"""Eye-on-base calibration of a PLC camera from an AprilTag on a robot's flange: the pure core.

The camera is fixed; a 36h11 tag is fixed to the robot's flange at an unknown
``flange_from_tag``; the robot shows it at N poses whose ``base_from_flange`` the robot's
kinematics give. Per image: detect the tag's four corners (``cv2.aruco.ArucoDetector``, the
AprilTag dictionary, sub-pixel corner refinement) and its pose (``solvePnP``,
``SOLVEPNP_IPPE_SQUARE``). Then the robot-world/hand-eye problem
``camera_from_tag_i = camera_from_base · base_from_flange_i · flange_from_tag`` is solved in
closed form (``cv2.calibrateRobotWorldHandEye``, Shah's method) and refined by least squares
over the reprojection error of every corner in every image (``scipy.optimize.least_squares``),
which also gives the solution's covariance.

OpenCV states the problem for a camera on the gripper and a target fixed in the world; ours is
its mirror image, mapped term by term in :func:`closed_form`.

Nothing here knows the simulator: images in, poses out, so it runs on a real camera's images
as it does on the simulated device's. Never imports zenoh or a service.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from common.config import IntrinsicsConfig

TAG_FAMILY = "tag36h11"


class CalibrationError(ValueError):
    """The calibration cannot be computed from what it was given (too few usable images,
    a degenerate set of poses)."""


@dataclass(frozen=True, eq=False)
class Camera:
    """Pinhole camera: K (3, 3), distortion coefficients (OpenCV order; zeros for the
    simulated camera), image size. Pixel centres at integer coordinates, as in SensorModel."""

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int

    @classmethod
    def from_intrinsics(cls, k: IntrinsicsConfig, dist: Sequence[float] = (0.0, 0.0, 0.0, 0.0, 0.0)) -> "Camera":
        """The camera of a sensor's configured intrinsics."""
        K = np.array([[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]])
        return cls(K, np.asarray(dist, dtype=np.float64), k.width, k.height)

    def project(self, points_camera: np.ndarray) -> np.ndarray:
        """(..., 3) points in the camera frame -> (..., 2) pixels (distortion-free: see
        :meth:`undistort` for the measured side)."""
        p = np.asarray(points_camera, dtype=np.float64)
        z = p[..., 2]
        return np.stack([self.K[0, 0] * p[..., 0] / z + self.K[0, 2], self.K[1, 1] * p[..., 1] / z + self.K[1, 2]], axis=-1)

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """(N, 2) measured pixels -> (N, 2) where a distortion-free camera would see them."""
        if not np.any(self.dist):
            return np.asarray(pixels, dtype=np.float64)
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(pts, self.K, self.dist, P=self.K).reshape(-1, 2)


@dataclass(frozen=True, eq=False)
class TagSpec:
    """The tag: its 36h11 id and the side of its black square (m)."""

    tag_id: int
    size_m: float

    def corners_in_tag(self) -> np.ndarray:
        """(4, 3) corners in the tag frame (x right, y up the print, z out of it), in the
        detector's order: top-left, top-right, bottom-right, bottom-left."""
        h = 0.5 * self.size_m
        return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True, eq=False)
class Observation:
    """One robot pose: the flange pose from the robot's kinematics, (4, 4), and the tag's
    four detected corners, (4, 2) pixels in the detector's order."""

    base_from_flange: np.ndarray
    corners_px: np.ndarray


@dataclass(frozen=True, eq=False)
class Calibration:
    """The solution. base_from_camera and flange_from_tag (4, 4); reprojection residuals after
    refinement: overall RMS and per pose (px); 1-sigma uncertainty of the camera's position
    (m, per base axis) and orientation (rad, per axis of the rotation vector) from the
    least-squares covariance scaled by the residuals; the closed-form start for comparison."""

    base_from_camera: np.ndarray
    flange_from_tag: np.ndarray
    reproj_rms_px: float
    per_pose_rms_px: np.ndarray
    sigma_position_m: np.ndarray
    sigma_rotation_rad: np.ndarray
    initial_base_from_camera: np.ndarray
    rejected: tuple[int, ...] = ()

    @property
    def poses(self) -> int:
        return len(self.per_pose_rms_px)


# --------------------------------------------------------------------------- small helpers


def make_pose(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(4, 4) from a (3, 3) rotation (or a (3,) rotation vector) and a (3,) translation."""
    rot = np.asarray(rotation, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(rot.ravel()).as_matrix() if rot.size == 3 else rot
    out[:3, 3] = np.asarray(translation, dtype=np.float64).ravel()
    return out


def invert(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform."""
    out = np.eye(4)
    out[:3, :3] = pose[:3, :3].T
    out[:3, 3] = -pose[:3, :3].T @ pose[:3, 3]
    return out


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error deg) between two (4, 4) poses of the same frame."""
    dt = float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]))
    rel = estimate[:3, :3].T @ truth[:3, :3]
    angle = math.degrees(math.acos(max(-1.0, min(1.0, 0.5 * (np.trace(rel) - 1.0)))))
    return dt, angle


# --------------------------------------------------------------------------- detection


def to_gray8(image: np.ndarray) -> np.ndarray:
    """A camera image as 8-bit grey: uint8 passes through, float is read as 0..1."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"image must be (H, W) grey, got shape {img.shape}")
    if img.dtype == np.uint8:
        return img
    return np.clip(np.rint(img.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)


def make_detector() -> cv2.aruco.ArucoDetector:
    """The AprilTag 36h11 detector with sub-pixel corner refinement, tuned for small tags
    (a tag ~25 px across: 3 px per code cell)."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 2
    params.cornerRefinementMaxIterations = 50
    params.cornerRefinementMinAccuracy = 0.005
    params.minMarkerPerimeterRate = 0.02
    params.adaptiveThreshWinSizeMin = 3
    params.adaptiveThreshWinSizeStep = 4
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    return cv2.aruco.ArucoDetector(dictionary, params)


def detect_tag(image: np.ndarray, tag_id: int, detector: cv2.aruco.ArucoDetector | None = None) -> np.ndarray | None:
    """The four corners (4, 2) float64 px of tag ``tag_id`` in a grey image (H, W), in the
    detector's order (top-left, top-right, bottom-right, bottom-left of the print), or None
    when it is not found exactly once."""
    det = detector or make_detector()
    corners, ids, _ = det.detectMarkers(to_gray8(image))
    if ids is None:
        return None
    hits = [c for c, i in zip(corners, ids.ravel()) if int(i) == tag_id]
    if len(hits) != 1:
        return None
    return np.asarray(hits[0], dtype=np.float64).reshape(4, 2)


def refine_corners(image: np.ndarray, corners_px: np.ndarray, *, iterations: int = 2, samples_per_side: int = 24) -> np.ndarray:
    """Corners (4, 2) of a tag re-located from its black square's four edges.

    ArUco's corner refinements (sub-pixel, contour, AprilTag) leave 0.66-0.84 px RMS on a tag
    ~25 px across, this 0.11 px (the simulated device's images, docs/calibration.md): the
    edges hold far more information than the corners. Along each side, at ``samples_per_side`` points
    away from its ends, the image is sampled across the edge (bilinear, within half a code
    cell on either side, so inside the one-cell black border and the white margin), the
    sub-pixel crossing of the level halfway between that side's black and white is found, a
    line is fitted through the crossings (total least squares), and each corner is the
    intersection of its two sides' lines. A symmetric blur leaves a straight edge's halfway
    crossing in place, so defocus does not bias it. Returns the input unchanged where a side
    gives too few crossings.
    """
    from scipy.ndimage import map_coordinates

    img = np.asarray(image, dtype=np.float64)
    c = np.asarray(corners_px, dtype=np.float64).reshape(4, 2).copy()
    for _ in range(iterations):
        centre = c.mean(axis=0)
        lines = []
        for k in range(4):
            a, b = c[k], c[(k + 1) % 4]
            length = float(np.linalg.norm(b - a))
            t = (b - a) / length
            n = np.array([t[1], -t[0]])
            if n @ (0.5 * (a + b) - centre) < 0:
                n = -n  # outward
            reach = 0.5 * length / 8.0  # half a cell: the tag is 8 cells across, its margin one
            offsets = np.linspace(-reach, reach, max(9, int(math.ceil(reach / 0.1)) | 1))
            along = a + np.linspace(0.15, 0.85, samples_per_side)[:, None] * (b - a)  # (S, 2)
            pts = along[:, None, :] + offsets[None, :, None] * n  # (S, D, 2) as (x, y)
            prof = map_coordinates(img, [pts[..., 1].ravel(), pts[..., 0].ravel()], order=1, mode="nearest").reshape(pts.shape[:2])
            dark, bright = float(np.median(prof[:, 0])), float(np.median(prof[:, -1]))
            if bright - dark < 10.0:
                return np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
            level = 0.5 * (dark + bright)
            found = []
            for s_idx in range(len(along)):
                p = prof[s_idx]
                above = np.flatnonzero((p[:-1] < level) & (p[1:] >= level))
                if above.size != 1:
                    continue  # no clean single crossing here (noise, a neighbouring cell)
                i = int(above[0])
                d = offsets[i] + (level - p[i]) / (p[i + 1] - p[i]) * (offsets[i + 1] - offsets[i])
                found.append(along[s_idx] + d * n)
            if len(found) < max(4, samples_per_side // 3):
                return np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
            q = np.array(found)
            mean = q.mean(axis=0)
            _, _, vt = np.linalg.svd(q - mean)
            normal = vt[1]
            lines.append((normal, float(normal @ mean)))  # normal . x = offset
        new = np.empty_like(c)
        for k in range(4):
            (n1, d1), (n0, d0) = lines[k], lines[(k - 1) % 4]  # corner k joins sides k-1 and k
            new[k] = np.linalg.solve(np.array([n0, n1]), np.array([d0, d1]))
        if not np.all(np.isfinite(new)) or np.abs(new - c).max() > 3.0:
            return np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
        c = new
    return c


def tag_pose(corners_px: np.ndarray, camera: Camera, tag: TagSpec) -> np.ndarray:
    """camera_from_tag (4, 4) from one image's corners (solvePnP, IPPE_SQUARE)."""
    ok, rvec, tvec = cv2.solvePnP(tag.corners_in_tag(), np.asarray(corners_px, dtype=np.float64).reshape(4, 1, 2),
                                  camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        raise CalibrationError("solvePnP failed on a tag's corners")
    return make_pose(rvec, tvec)


# --------------------------------------------------------------------------- solving


def closed_form(camera_from_tags: Sequence[np.ndarray], base_from_flanges: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(camera_from_base, flange_from_tag) from per-image tag poses and flange poses, with
    ``cv2.calibrateRobotWorldHandEye`` (Shah).

    OpenCV solves cam_T_world · world_T_base = cam_T_gripper · gripper_T_base for a camera on
    the gripper. Inverting ours, tag_T_camera = tag_T_flange · flange_T_base · base_T_camera,
    is that equation with OpenCV's "camera" our tag, its "gripper" our flange, its "world" our
    camera: so its base2world is our camera_from_base and its gripper2cam our tag_from_flange.
    """
    if len(camera_from_tags) < 3:
        raise CalibrationError(f"the hand-eye problem needs at least 3 poses, got {len(camera_from_tags)}")
    tag_from_camera = [invert(p) for p in camera_from_tags]
    flange_from_base = [invert(p) for p in base_from_flanges]
    r_b2w, t_b2w, r_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(
        [p[:3, :3] for p in tag_from_camera], [p[:3, 3].reshape(3, 1) for p in tag_from_camera],
        [p[:3, :3] for p in flange_from_base], [p[:3, 3].reshape(3, 1) for p in flange_from_base],
        method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH)
    return make_pose(r_b2w, t_b2w), invert(make_pose(r_g2c, t_g2c))


def _unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return make_pose(x[0:3], x[3:6]), make_pose(x[6:9], x[9:12])


def _pack(base_from_camera: np.ndarray, flange_from_tag: np.ndarray) -> np.ndarray:
    return np.concatenate([Rotation.from_matrix(base_from_camera[:3, :3]).as_rotvec(), base_from_camera[:3, 3],
                           Rotation.from_matrix(flange_from_tag[:3, :3]).as_rotvec(), flange_from_tag[:3, 3]])


def reprojection_residuals(base_from_camera: np.ndarray, flange_from_tag: np.ndarray, observations: Sequence[Observation],
                           camera: Camera, tag: TagSpec, measured_px: np.ndarray | None = None) -> np.ndarray:
    """(N, 4, 2) predicted minus measured corner pixels (measured undistorted unless given)."""
    corners = tag.corners_in_tag()
    camera_from_base = invert(base_from_camera)
    chains = np.stack([camera_from_base @ o.base_from_flange @ flange_from_tag for o in observations])  # (N, 4, 4)
    pts = np.einsum("nij,kj->nki", chains[:, :3, :3], corners) + chains[:, None, :3, 3]
    if measured_px is None:
        measured_px = np.stack([camera.undistort(o.corners_px) for o in observations])
    return camera.project(pts) - measured_px


def refine(base_from_camera: np.ndarray, flange_from_tag: np.ndarray, observations: Sequence[Observation],
           camera: Camera, tag: TagSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares refinement of both unknowns over every corner's reprojection error.
    Returns (base_from_camera, flange_from_tag, covariance (12, 12) of [rotvec, t] of each)."""
    measured = np.stack([camera.undistort(o.corners_px) for o in observations])

    def fun(x: np.ndarray) -> np.ndarray:
        a, b = _unpack(x)
        return reprojection_residuals(a, b, observations, camera, tag, measured).ravel()

    sol = least_squares(fun, _pack(base_from_camera, flange_from_tag), method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12)
    a, b = _unpack(sol.x)
    m, n = sol.fun.size, sol.x.size
    dof = max(m - n, 1)
    s2 = float(sol.fun @ sol.fun) / dof
    cov = np.linalg.pinv(sol.jac.T @ sol.jac) * s2
    return a, b, cov


def solve(observations: Sequence[Observation], camera: Camera, tag: TagSpec) -> Calibration:
    """Calibrate from N >= 3 observations (N >= 6 recommended): closed form from each image's
    tag pose, then least squares on the reprojection error of every corner."""
    obs = list(observations)
    if len(obs) < 3:
        raise CalibrationError(f"need at least 3 usable images of the tag, got {len(obs)}")
    for i, o in enumerate(obs):
        if np.asarray(o.base_from_flange).shape != (4, 4) or np.asarray(o.corners_px).shape != (4, 2):
            raise ValueError(f"observation {i}: base_from_flange must be (4, 4) and corners_px (4, 2)")
    camera_from_tags = [tag_pose(o.corners_px, camera, tag) for o in obs]
    camera_from_base, flange_from_tag = closed_form(camera_from_tags, [o.base_from_flange for o in obs])
    initial = invert(camera_from_base)
    base_from_camera, flange_from_tag, cov = refine(initial, flange_from_tag, obs, camera, tag)
    res = reprojection_residuals(base_from_camera, flange_from_tag, obs, camera, tag)
    per_pose = np.sqrt((res**2).sum(axis=2).mean(axis=1))
    rms = float(np.sqrt((res**2).sum(axis=2).mean()))
    return Calibration(
        base_from_camera=base_from_camera,
        flange_from_tag=flange_from_tag,
        reproj_rms_px=rms,
        per_pose_rms_px=per_pose,
        sigma_position_m=np.sqrt(np.clip(np.diag(cov)[3:6], 0.0, None)),
        sigma_rotation_rad=np.sqrt(np.clip(np.diag(cov)[0:3], 0.0, None)),
        initial_base_from_camera=initial,
    )


def solve_robust(observations: Sequence[Observation], camera: Camera, tag: TagSpec, *, outlier_factor: float = 4.0,
                 outlier_floor_px: float = 0.5, min_poses: int = 6) -> Calibration:
    """:func:`solve`, then drop the worst image while its RMS exceeds ``outlier_factor`` times
    the median of the others and ``outlier_floor_px`` (a tag partly hidden, a misdetection),
    keeping at least ``min_poses``. ``rejected`` names the dropped images by their index in
    ``observations``."""
    keep = list(range(len(observations)))
    while True:
        cal = solve([observations[i] for i in keep], camera, tag)
        worst = int(np.argmax(cal.per_pose_rms_px))
        rest = np.delete(cal.per_pose_rms_px, worst)
        bound = max(outlier_floor_px, outlier_factor * float(np.median(rest))) if rest.size else math.inf
        if len(keep) <= min_poses or cal.per_pose_rms_px[worst] <= bound:
            rejected = tuple(sorted(set(range(len(observations))) - set(keep)))
            return replace(cal, rejected=rejected)
        del keep[worst]


def observe(images: Sequence[np.ndarray], base_from_flanges: Sequence[np.ndarray], tag: TagSpec) -> tuple[list[Observation], list[int]]:
    """Detect and refine the tag in each image: (observations, index of each one's image);
    images where the tag is not found once are left out."""
    detector = make_detector()
    obs, used = [], []
    for i, (img, pose) in enumerate(zip(images, base_from_flanges)):
        gray = to_gray8(img)
        corners = detect_tag(gray, tag.tag_id, detector)
        if corners is None:
            continue
        obs.append(Observation(np.asarray(pose, dtype=np.float64), refine_corners(gray, corners)))
        used.append(i)
    return obs, used


def calibrate_images(images: Sequence[np.ndarray], base_from_flanges: Sequence[np.ndarray], camera: Camera, tag: TagSpec,
                     *, min_poses: int = 6) -> tuple[Calibration, list[int]]:
    """The whole procedure on captured images: detect, solve, refine, reject outliers.
    Returns the calibration and, per observation it used, the index of its image
    (``calibration.rejected`` indexes into that list). CalibrationError with fewer than
    ``min_poses`` images where the tag was found."""
    obs, used = observe(images, base_from_flanges, tag)
    if len(obs) < min_poses:
        raise CalibrationError(f"the tag was found in {len(obs)} of {len(images)} images; at least {min_poses} are needed "
                               "(check that it faces the camera, is lit and is not hidden)")
    return solve_robust(obs, camera, tag, min_poses=min_poses), used
