"""``plcsafe bench render``: how fast the simulated device images the testbed.

Full resolution by default (640 rows x 512 columns), the testbed's sensor plc-blue, all four GP4
arms in motion (a new world every frame, their links from their joints) and a person standing in
view, imaging a planar curtain through the arms' shoulders (the worst case for the renderer: every
column's slab crosses the arms). Reports the median time of ``SimDevice.image()`` (fps =
1000 / ms_p50) and, separately, of ``set_world()``, which only queues the snapshot:
``image()`` converts the snapshots it renders (robot links from their joints), so its time
includes that. JSON names (fps, rows, cols, ms_p50) are read by tooling: keep them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from common.config import load_cell
from common.messages import Shape, WorldState
from common.sensor import SensorModel
from services.plc_driver.scheduler import planar_ranges
from lab.probe import probe_record


def _pose(xyz) -> np.ndarray:
    out = np.eye(4)
    out[:3, 3] = xyz
    return out


def person_shapes(x_m: float, y_m: float, reflectance: float = 0.5) -> list[Shape]:
    """A standing person as primitives: legs, torso, arms (capsules) and head (sphere)."""
    parts = [
        ("capsule", (x_m - 0.1, y_m, 0.45), (0.07, 0.76, 0.0)),
        ("capsule", (x_m + 0.1, y_m, 0.45), (0.07, 0.76, 0.0)),
        ("capsule", (x_m, y_m, 1.2), (0.16, 0.5, 0.0)),
        ("capsule", (x_m - 0.25, y_m, 1.15), (0.05, 0.55, 0.0)),
        ("capsule", (x_m + 0.25, y_m, 1.15), (0.05, 0.55, 0.0)),
        ("sphere", (x_m, y_m, 1.68), (0.11, 0.0, 0.0)),
    ]
    return [Shape(owner="person", kind=k, world_from_shape=_pose(p), size_m=list(s), reflectance=reflectance) for k, p, s in parts]


def person_spot(model: SensorModel, cell) -> tuple[float, float]:
    """World (x, y) where a standing person's torso is in view and in the laser's reach, clear of the tables."""
    wfs = model.world_from_sensor
    for s_row in (-0.5, 0.5, -0.4, 0.4, -0.3, 0.3):
        for u in (0.05, 0.0, 0.1, -0.05, 0.15):
            d = wfs[:3, :3] @ np.array([u, s_row, 1.0])
            o = wfs[:3, 3]
            p = o + (1.2 - o[2]) / d[2] * d
            if all(abs(p[0] - b.center_xyz_m[0]) > 0.5 * b.size_m[0] + 0.45 or abs(p[1] - b.center_xyz_m[1]) > 0.5 * b.size_m[1] + 0.45 for b in cell.static.boxes):
                return float(p[0]), float(p[1])
    return float(wfs[0, 3]), float(wfs[1, 3])


def arms_depth_m(model: SensorModel, cell) -> float:
    """Sensor depth of the guarded arms' shoulders (0.33 m above their bases): a curtain there cuts them."""
    guards = cell.sensor(model.sensor_id).guards
    pts = np.array([cell.robot(r).world_from_base[:3, 3] + (0.0, 0.0, 0.33) for r in guards])
    return float(np.median(model.to_sensor(pts)[:, 2]))


def moving_world(cell, frame: int, fps: float, person: list[Shape]) -> WorldState:
    """The cell's robots on smooth pick-and-place-like joint paths at frame `frame`."""
    t = frame / fps
    robots = [r.id for r in cell.robots]
    positions = []
    for k, _ in enumerate(robots):
        ph = 1.3 * k
        positions.append(np.array([
            0.8 * np.sin(1.1 * t + ph), 0.3 + 0.35 * np.sin(0.9 * t + ph), -0.3 + 0.3 * np.sin(1.3 * t + ph),
            0.5 * np.sin(2.0 * t), -0.6 + 0.4 * np.sin(1.7 * t + ph), np.sin(3.0 * t),
        ]))
    return WorldState(stamp_ns=int(t * 1e9), seq=frame, sim_time_ns=int(t * 1e9), robots=robots, positions=positions, shapes=person)


def main(argv: list[str]) -> int:
    """Run the render benchmark and print figures (JSON with --json)."""
    ap = argparse.ArgumentParser(prog="plcsafe bench render", description=__doc__.splitlines()[0])
    ap.add_argument("--cell", default="testbed")
    ap.add_argument("--sensor", default="plc-blue")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--decimate", type=int, default=1)
    ap.add_argument("--depth-m", type=float, default=None, help="depth of the planar curtain (default: through the guarded arms' shoulders)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--motion-blocks", type=int, default=None, help="rolling-shutter column blocks (default: the device's)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from services.plc_driver.devices.sim import SimDevice

    cell = load_cell(args.cell)
    cfg = cell.sensor(args.sensor)
    extra = {} if args.motion_blocks is None else {"motion_blocks": args.motion_blocks}
    dev = SimDevice(SensorModel.from_config(cfg), cell, seed=args.seed, decimate=args.decimate, **extra)
    fps_cam = cfg.fps
    person = person_shapes(*person_spot(dev.model, cell))
    depth_m = args.depth_m if args.depth_m is not None else round(arms_depth_m(dev.model, cell), 3)
    ranges = planar_ranges(dev.model, depth_m)
    worlds = [moving_world(cell, i, fps_cam, person) for i in range(args.frames)]
    for i in range(5):  # warm-up (Pinocchio data, caches)
        dev.set_world(worlds[i])
        dev.image(ranges, 0)
    t_world, t_image, lit = [], [], []
    period_ns = int(1e9 / fps_cam)
    for i, w in enumerate(worlds):
        t0 = time.perf_counter()
        dev.set_world(w)
        t1 = time.perf_counter()
        f = dev.image(ranges, i * period_ns)
        t2 = time.perf_counter()
        t_world.append(t1 - t0)
        t_image.append(t2 - t1)
        lit.append(int((f.intensity > cfg.noise_floor).sum()))
    ms = np.array(t_image) * 1e3
    ms_w = np.array(t_world) * 1e3
    out = {
        "fps": round(1000.0 / float(np.median(ms)), 1),
        "rows": dev.rows,
        "cols": dev.cols,
        "ms_p50": round(float(np.median(ms)), 3),
        "ms_p90": round(float(np.percentile(ms, 90)), 3),
        "set_world_ms_p50": round(float(np.median(ms_w)), 3),
        "fps_with_world": round(1000.0 / float(np.median(ms + ms_w)), 1),
        "frames": args.frames,
        "rendered": {
            "sensor": args.sensor,
            "robots_in_motion": len(cell.robots),
            "person_primitives": len(person),
            "dynamic_primitives": len(dev._solids),
            "curtain": f"planar at depth {depth_m} m",
            "motion_blocks": dev.motion_blocks,
            "lit_pixels_p50": int(np.median(lit)),
        },
    }
    out["probe"] = probe_record()
    if args.json:
        print(json.dumps(out))
    else:
        print(f"  machine-speed probe: {out['probe']['loop_3m_s']} s for the 3 M-iteration loop")
        print(f"render {out['rows']}x{out['cols']}: {out['fps']} fps (image() p50 {out['ms_p50']} ms, p90 {out['ms_p90']} ms; set_world p50 {out['set_world_ms_p50']} ms)")
        print(f"  {out['rendered']}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
