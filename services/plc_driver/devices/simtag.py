"""A printed AprilTag fixed to a robot's flange, rendered into the simulated camera's image.

Used by ``SimDevice.flood_image`` so that a hand-eye calibration (``plcsafe calibrate``) runs
in simulation on the same kind of image a real PLC camera gives with its laser off: the cell
in ambient (or flood) light, a 36h11 tag on a white plate at the robot's flange.

Tag frame (OpenCV's marker convention, so the detector's corners and solvePnP's
``SOLVEPNP_IPPE_SQUARE`` object points match it): origin at the tag's centre, x to the right
of the printed image, y up it, z out of the printed face. ``size_m`` is the side of the black
square (the marker's outer border); the white plate around it reaches ``margin_cells`` cells
further on every side. The texture is the dictionary's own bitmap
(``cv2.aruco.generateImageMarker``), one texel per cell, so sampling it at a point of the
plate is exact: a pixel's value is the average over ``supersample``² sub-pixel rays, each
intersected exactly with the plate's plane.

Pure numpy (OpenCV only for the tag's bitmap); never imports zenoh.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from services.plc_driver.geometry import View, pixel_rects

TAG_WHITE = 0.85  # reflectance of the plate's white (matte printed paper in NIR)
TAG_BLACK = 0.04  # reflectance of the printed black
PLATE_BACK = 0.5  # the plate's unprinted back


@dataclass(frozen=True, eq=False)
class FlangeTag:
    """An AprilTag (family 36h11) on a plate fixed to a robot's flange.

    robot: the robot carrying it; frame: the robot frame it is fixed to (``tool0``, the
    flange); flange_from_tag: (4, 4) pose of the tag frame in that frame; tag_id: the
    36h11 code; size_m: side of the black square; margin_cells: white plate border, in cells
    (a 36h11 tag is 8 cells across, its 6 x 6 code inside a one-cell black border; with one
    cell of white the blur carries what lies beyond the plate into the margin).
    """

    robot: str
    tag_id: int
    size_m: float
    flange_from_tag: np.ndarray = field(repr=False)
    frame: str = "tool0"
    margin_cells: float = 2.0

    def __post_init__(self) -> None:
        pose = np.asarray(self.flange_from_tag, dtype=np.float64)
        if pose.shape != (4, 4):
            raise ValueError(f"flange_from_tag must be (4, 4), got {pose.shape}")
        if not (self.size_m > 0 and self.margin_cells >= 0):
            raise ValueError(f"tag size_m must be > 0 and margin_cells >= 0, got {self.size_m}, {self.margin_cells}")
        if not 0 <= self.tag_id < 587:
            raise ValueError(f"tag_id must be a 36h11 code, 0..586, got {self.tag_id}")

    @property
    def cell_m(self) -> float:
        """Side of one cell of the code (the tag is 8 cells across)."""
        return self.size_m / 8.0

    @property
    def plate_half_m(self) -> float:
        """Half the side of the white plate."""
        return 0.5 * self.size_m + self.margin_cells * self.cell_m

    def corners_in_tag(self) -> np.ndarray:
        """(4, 3) the black square's corners in the tag frame, in the detector's order:
        top-left, top-right, bottom-right, bottom-left of the printed image."""
        h = 0.5 * self.size_m
        return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@lru_cache(maxsize=64)
def tag_bitmap(tag_id: int) -> np.ndarray:
    """(8, 8) reflectance of a 36h11 tag, one texel per cell, row 0 at the top of the print."""
    import cv2  # only the simulated tag needs OpenCV

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    bits = cv2.aruco.generateImageMarker(dictionary, int(tag_id), 8, borderBits=1)
    out = np.where(bits > 127, TAG_WHITE, TAG_BLACK)
    out.setflags(write=False)
    return out


def render_tag(view: View, tag: FlangeTag, sensor_from_tag: np.ndarray, scene_depth_m: np.ndarray,
               scene_value: np.ndarray, *, supersample: int = 4) -> tuple[tuple[int, int, int, int] | None, np.ndarray]:
    """The tag plate composited over a scene, per pixel by exact ray-plane intersection.

    view: the camera (origin at the sensor origin); sensor_from_tag (4, 4); scene_depth_m and
    scene_value (H, W): the depth (inf = nothing) and image value of everything else. Each
    pixel is the mean of ``supersample``² sub-pixel rays: a ray that meets the plate in front
    of the scene's depth at that pixel takes the plate's value there (tag texture on the
    printed face, ``PLATE_BACK`` on the back), any other takes the scene's. Returns the
    pixel rectangle (row0, row1, col0, col1) that was composited and its (h, w) float64
    values, or (None, empty) when the plate is out of view.
    """
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    half = tag.plate_half_m
    rects, ok, _ = pixel_rects(view, sensor_from_tag[None], np.array([[half, half, 1e-4]]))
    if not ok[0]:
        return None, np.zeros((0, 0))
    r0, r1, c0, c1 = (int(v) for v in rects[0])
    k = supersample
    offsets = (np.arange(k) + 0.5) / k - 0.5  # sub-pixel centres, pixel centres at integers
    rows = (np.arange(r0, r1)[:, None] + offsets[None, :]).ravel()  # (h*k,)
    cols = (np.arange(c0, c1)[:, None] + offsets[None, :]).ravel()  # (w*k,)
    s = (rows - view.cy) / view.fy
    u = (cols - view.cx) / view.fx
    rot, origin = sensor_from_tag[:3, :3], sensor_from_tag[:3, 3] - view.origin_sensor
    n = rot[:, 2]
    den = n[0] * u[None, :] + n[1] * s[:, None] + n[2]  # (h*k, w*k): n . (u, s, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = float(n @ origin) / den  # depth of the plane along each sub-ray
    px = t * u[None, :] - origin[0]
    py = t * s[:, None] - origin[1]
    pz = t - origin[2]
    x = rot[0, 0] * px + rot[1, 0] * py + rot[2, 0] * pz  # R^T (p - o), in the tag frame
    y = rot[0, 1] * px + rot[1, 1] * py + rot[2, 1] * pz
    h, w = r1 - r0, c1 - c0
    scene_t = np.repeat(np.repeat(scene_depth_m[r0:r1, c0:c1], k, axis=0), k, axis=1)
    hit = np.isfinite(t) & (t > 0) & (np.abs(x) <= half) & (np.abs(y) <= half) & (t < scene_t)
    bitmap = tag_bitmap(tag.tag_id)
    cell = tag.cell_m
    with np.errstate(invalid="ignore"):
        j = np.floor((x + 0.5 * tag.size_m) / cell)
        i = np.floor((0.5 * tag.size_m - y) / cell)
    on_code = hit & (i >= 0) & (i < 8) & (j >= 0) & (j < 8)
    value = np.repeat(np.repeat(scene_value[r0:r1, c0:c1], k, axis=0), k, axis=1).astype(np.float64)
    facing = den < 0  # the ray meets the printed face (its normal points back at the camera)
    value[hit] = np.where(facing[hit], TAG_WHITE, PLATE_BACK)
    code = on_code & facing
    value[code] = bitmap[i[code].astype(np.intp), j[code].astype(np.intp)]
    return (r0, r1, c0, c1), value.reshape(h, k, w, k).mean(axis=(1, 3))
