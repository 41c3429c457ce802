"""Moving-object benchmark: the figures of issue 18's mover table, with detection on and off.

Rendered scenes (`vslam.synthetic.movers`, cached under --cache):
- "movers": the default circle with five boxes crossing the view (up to ~30 % of the image),
  against the same scene without movers;
- "crossing": one long box filling ~50 % of the image for ~10 frames, against the same scene
  without it.

Figures, each with detection on (the `synthetic` preset) and off ("before"):
- ego ATE (SE(3) alignment, final poses) with movers / without movers: ratio (target <= 1.2x);
- crossing: mean per-frame translation error of the front-end poses over the frames where the
  mover covers >= 30 % of the image, against the same frames without the mover (target <= 2x),
  and `follow`: the largest share of the mover's per-frame displacement (camera frame) that the
  ego estimate took over in one such frame (1 = tracking followed the mover; "followed" when
  > 0.5);
- mover centroids: each reported object is matched to the ground-truth box most of its pixels
  fall on (label mask). The reported centroid is the mean of the object's visible points, so it
  is compared in the camera frame (ego drift removed) with the mean of the true surface points
  at the same pixels (each pixel's ray cast onto the true box): `centroid_err_visible`, the
  target's measure (within 0.3 m). The distance to the true box centre, biased by half the
  box's depth since only the faces toward the camera are seen, is printed too;
- static points called moving: points reported on objects whose pixel (and its 8 neighbours)
  is static in the label mask, over all tracked points (target <= 2 %), and the share of the
  reported points that are static (purity);
- recall: frames x movers covering >= 1 % of the image that have a reported object on them.

Then kitti_seqA (ATE on and off, must not get worse) and kitti_raw_0001 (real traffic, no
ground truth): objects found and frames with objects.

    python benchmarks/movers.py [--only movers,crossing,kitti] [--cache DIR]
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vslam.eval import ate
from vslam.frontend.result import FrameResult
from vslam.geometry.se3 import invert_se3, transform_points
from vslam.io import open_sequence
from vslam.pipeline.pipeline import Pipeline, PipelineConfig, PipelineResult
from vslam.synthetic.movers import MoverState, read_labels, read_movers
from vslam.synthetic.render import RenderConfig, cached_sequence

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
log = logging.getLogger("bench.movers")


def report(name: str, value: float | int | str, unit: str = "") -> None:
    text = value if isinstance(value, str) else f"{value:.4g}"
    print(f"{name} = {text}{(' ' + unit) if unit else ''}", flush=True)


@dataclass
class Run:
    result: PipelineResult
    frames: list[FrameResult]
    seconds: float


def run(folder: Path, preset: str, detect: bool) -> Run:
    """The pipeline on a sequence folder, with the per-frame front-end results."""
    seq = open_sequence(folder)
    cfg = PipelineConfig.preset(preset)
    movers = cfg.frontend.movers.with_(enabled=detect)
    cfg = cfg.with_(frontend=cfg.frontend.with_(movers=movers))
    pipeline = Pipeline(seq.camera, cfg)
    frames: list[FrameResult] = []
    process = pipeline.tracker.process

    def keep(frame):  # type: ignore[no-untyped-def]
        res = process(frame)
        frames.append(res)
        return res

    pipeline.tracker.process = keep  # type: ignore[method-assign]
    t0 = time.perf_counter()
    result = pipeline.run(seq)
    return Run(result, frames, time.perf_counter() - t0)


def ego_ate(r: Run, gt: np.ndarray) -> float:
    return ate(r.result.world_from_cam, gt[r.result.frame_indices], "se3").rmse


def step_errors(r: Run, gt: np.ndarray) -> dict[int, np.ndarray]:
    """Frame index -> (3,) error of the front end's per-frame translation, previous camera frame."""
    poses = {f.index: f.world_from_cam for f in r.frames if f.world_from_cam is not None}
    out = {}
    for k, pose in poses.items():
        if k - 1 in poses:
            est = invert_se3(poses[k - 1]) @ pose
            true = invert_se3(gt[k - 1]) @ gt[k]
            out[k] = est[:3, 3] - true[:3, 3]
    return out


def box_hits(state: MoverState, world_from_cam: np.ndarray, rays_cam: np.ndarray) -> np.ndarray:
    """(N, 3) world points where camera rays (N, 3) first hit the true box (NaN on a miss)."""
    obj_from_world = invert_se3(state.world_from_object)
    origin = transform_points(obj_from_world @ world_from_cam, np.zeros((1, 3)))[0]
    dirs = rays_cam @ (obj_from_world[:3, :3] @ world_from_cam[:3, :3]).T
    half = state.size / 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - origin) / dirs
        t2 = (half - origin) / dirs
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (t_far >= np.maximum(t_near, 0.0)) & np.isfinite(t_near)
    local = origin + dirs * t_near[:, None]
    local[~hit] = np.nan
    return transform_points(state.world_from_object, local)


def score_objects(r: Run, folder: Path, gt: np.ndarray, tag: str) -> None:
    """Centroid, velocity, static-called-moving, purity and recall figures of a mover run."""
    seq = open_sequence(folder)
    states = read_movers(folder)
    K_inv = np.linalg.inv(seq.camera.left.K)
    err_vis, err_box, err_vel, ids_per_gt = [], [], [], {}
    static_called, reported, tracked = 0, 0, 0
    found: set[tuple[int, int]] = set()
    kernel = np.ones((3, 3), np.uint8)
    for f in r.frames:
        tracked += f.num_tracked
        if f.world_from_cam is None or not f.moving_objects:
            continue
        labels = read_labels(folder, f.index)
        near = cv2.dilate(labels.astype(np.uint8), kernel)  # any mover within one pixel
        by_id = {s.object_id: s for s in states[f.index]}
        cam_from_world = invert_se3(f.world_from_cam)
        for obj in f.moving_objects:
            u = np.clip(np.rint(obj.pixels[:, 0]).astype(int), 0, labels.shape[1] - 1)
            v = np.clip(np.rint(obj.pixels[:, 1]).astype(int), 0, labels.shape[0] - 1)
            lab = near[v, u]
            static_called += int((lab == 0).sum())
            reported += len(lab)
            if not (lab > 0).any():
                continue
            gid = int(np.bincount(lab[lab > 0]).argmax())
            found.add((f.index, gid))
            ids_per_gt.setdefault(gid, set()).add(obj.object_id)
            state = by_id[gid]
            rays = np.column_stack([obj.pixels, np.ones(len(obj.pixels))]) @ K_inv.T
            true_pts = box_hits(state, gt[f.index], rays)
            true_cam = transform_points(invert_se3(gt[f.index]), true_pts)
            est_cam = transform_points(cam_from_world, obj.centroid[None])[0]
            if np.isfinite(true_cam).all(axis=1).any():
                err_vis.append(np.linalg.norm(est_cam - np.nanmean(true_cam, axis=0)))
            box_cam = transform_points(
                invert_se3(gt[f.index]), state.world_from_object[None, :3, 3]
            )
            err_box.append(np.linalg.norm(est_cam - box_cam[0]))
            v_est = cam_from_world[:3, :3] @ obj.velocity
            v_true = invert_se3(gt[f.index])[:3, :3] @ state.velocity
            err_vel.append(np.linalg.norm(v_est - v_true))
    present = 0
    for k, frame_states in enumerate(states):
        for s in frame_states:
            labels_px = _pixels(folder, k, s.object_id)
            if labels_px >= 0.01:
                present += 1
    recall = len(found) / present if present else float("nan")
    report(
        f"{tag}_objects_reported", len({o.object_id for f in r.frames for o in f.moving_objects})
    )
    report(f"{tag}_ids_per_true_mover", np.mean([len(v) for v in ids_per_gt.values()] or [0]))
    report(f"{tag}_recall", recall)
    for name, errs in (("centroid_err_visible", err_vis), ("centroid_err_box", err_box)):
        e = np.asarray(errs)
        if e.size:
            report(f"{tag}_{name}_median", float(np.median(e)), "m")
            report(f"{tag}_{name}_p90", float(np.percentile(e, 90)), "m")
            report(f"{tag}_{name}_within_0.3m", float((e <= 0.3).mean()))
    if err_vel:
        report(f"{tag}_velocity_err_median", float(np.median(err_vel)), "m/s")
    report(f"{tag}_static_called_moving", 100.0 * static_called / max(tracked, 1), "% of tracked")
    report(f"{tag}_reported_points_static", 100.0 * static_called / max(reported, 1), "%")


_COVERAGE: dict[Path, list[dict[int, float]]] = {}


def _pixels(folder: Path, index: int, object_id: int) -> float:
    """Share of the image a true mover covers in a frame (from the label masks)."""
    if folder not in _COVERAGE:
        shares = []
        for k in range(len(read_movers(folder))):
            lab = read_labels(folder, k)
            counts = np.bincount(lab.ravel())
            shares.append({i: c / lab.size for i, c in enumerate(counts) if i > 0})
        _COVERAGE[folder] = shares
    return _COVERAGE[folder][index].get(object_id, 0.0)


def scene(name: str, preset: str, cache: Path) -> None:
    cfg = RenderConfig.preset(preset)
    with_movers = cached_sequence(cfg, cache)
    static = cached_sequence(cfg.with_(movers=0), cache)
    gt = open_sequence(with_movers).groundtruth
    assert gt is not None
    cover = [
        max([_pixels(with_movers, k, s.object_id) for s in st] or [0.0])
        for k, st in enumerate(read_movers(with_movers))
    ]
    report(f"{name}_max_coverage", 100.0 * max(cover), "% of the image")
    window = [k for k, c in enumerate(cover) if c >= 0.3]
    for detect in (True, False):
        key = "on" if detect else "off"
        r_m = run(with_movers, "synthetic", detect)
        r_s = run(static, "synthetic", detect)
        a_m, a_s = ego_ate(r_m, gt), ego_ate(r_s, gt)
        report(f"{name}_ate_movers[{key}]", a_m, "m")
        report(f"{name}_ate_static[{key}]", a_s, "m")
        report(f"{name}_ate_ratio[{key}]", a_m / a_s, "x")
        report(f"{name}_lost_frames[{key}]", len(r_m.result.lost_frames))
        report(f"{name}_ms_movers_per_frame[{key}]", r_m.result.timings_ms.get("movers", 0.0), "ms")
        if window:
            e_m, e_s = step_errors(r_m, gt), step_errors(r_s, gt)
            frames = [k for k in window if k in e_m and k in e_s]
            m = np.mean([np.linalg.norm(e_m[k]) for k in frames])
            s = np.mean([np.linalg.norm(e_s[k]) for k in frames])
            report(f"{name}_window_frames", len(frames))
            report(f"{name}_window_step_err_movers[{key}]", m, "m/frame")
            report(f"{name}_window_step_err_static[{key}]", s, "m/frame")
            report(f"{name}_window_step_err_ratio[{key}]", m / s, "x")
            follow = []
            states = read_movers(with_movers)
            for k in frames:
                vel = max(states[k], key=lambda st: _pixels(with_movers, k, st.object_id)).velocity
                disp = invert_se3(gt[k - 1])[:3, :3] @ (vel * 0.1)
                follow.append(float(-(e_m[k] @ disp) / (disp @ disp)))
            report(f"{name}_follow_max[{key}]", max(follow))
            report(f"{name}_followed_mover[{key}]", "yes" if max(follow) > 0.5 else "no")
        if detect:
            score_objects(r_m, with_movers, gt, name)
            static_called = sum(len(o.pixels) for f in r_s.frames for o in f.moving_objects)
            tracked = sum(f.num_tracked for f in r_s.frames)
            report(
                f"{name}_static_scene_points_called_moving", 100.0 * static_called / tracked, "%"
            )


def kitti() -> None:
    for name in ("kitti_seqA", "kitti_raw_0001"):
        folder = DATA / name
        if not folder.exists():
            print(f"{name}: skipped ({folder} not present)", flush=True)
            continue
        gt = open_sequence(folder).groundtruth
        figures = {}
        for detect in (True, False):
            key = "on" if detect else "off"
            r = run(folder, "kitti", detect)
            if detect:
                ids = {o.object_id for f in r.frames for o in f.moving_objects}
                with_objects = sum(bool(f.moving_objects) for f in r.frames)
                report(f"{name}_objects_found", len(ids))
                report(f"{name}_frames_with_objects", f"{with_objects} of {len(r.frames)}")
                report(f"{name}_ms_movers_per_frame", r.result.timings_ms.get("movers", 0.0), "ms")
            if gt is not None and name == "kitti_seqA":
                figures[key] = ego_ate(r, gt)
                report(f"{name}_ate[{key}]", figures[key], "m")
            elif not detect:
                break
        if len(figures) == 2:
            report(f"{name}_ate_change", 100.0 * (figures["on"] / figures["off"] - 1.0), "%")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="movers,crossing,kitti")
    parser.add_argument("--cache", type=Path, default=Path("/tmp/moverdata/cache"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    parts = set(args.only.split(","))
    if "movers" in parts:
        scene("movers", "movers", args.cache)
    if "crossing" in parts:
        scene("crossing", "mover_crossing", args.cache)
    if "kitti" in parts:
        kitti()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
