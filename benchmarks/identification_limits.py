"""Where identification recall is lost on the simulator: the run against idealised inputs.

For the scenes of ``benchmarks/identification.py`` (same cases and calibration: true
geometry, noise and NLoS detector tuned on the scene's own walk), but other seeds
(``3000 + 97 n + 13 k + s``), the offline run is compared with runs where one input is
made ideal, everything else unchanged:

``run``
    The pipeline as it is (offline; RTS-smoothed tag states).
``filtered_tags``
    Offline matching on the filtered (causal) tag states, as online uses.
``true_nlos``
    The NLoS detector replaced by the simulator's own labels (``UwbReadings.nlos_true``).
``true_tags``
    The tag tracks replaced by the true tag positions plus N(0, 0.3 m) noise per axis
    (covariance 0.3^2), at the tag's own reading times.
``detected``
    No tracker, no matcher: the share of the carriers' ground-truth boxes that some
    detection of the recording matches (a person box with the person box, or a head box
    with the head box, IoU >= 0.5; each class matched one to one per frame). Not a strict
    ceiling: the person tracker bridges short gaps between detections, and its rows there
    can cover boxes no detection matched (``row_oracle`` is the ceiling of the tracklets).
    ``undetected_visible_below_half`` (printed) is the share of the carriers' undetected
    boxes less than half visible (most of their box is someone in front of them).
``row_oracle`` / ``online_row_oracle``
    No matcher: the ``recall_ceiling`` of the ``run`` / ``online`` evaluation, the share
    of the carriers' boxes some row of those tracklets covers: the most any matcher could
    reach on them (every such row revealed with its person's tag; a carrier's box that
    no tracklet row covers is lost to every one).
``tracklet_oracle``
    No matcher: every tracklet of at least 20 rows is revealed with the tag of the
    person most of its rows belong to (boxes matched as in the evaluation). The recall
    this reaches is the most a tracklet-level matcher could get from these tracklets;
    its misidentification comes from tracklets that switch people.
    ``online_tracklet_oracle``: the same on the online tracklets (each revealed from its
    first row: not causal, an upper bound for a tracklet-level online matcher).
``person_ids``
    The matcher unchanged, on tracklets whose ids are replaced by the true person of each
    row (boxes matched as in the evaluation; a row matching no one, or a second row of
    one person in a frame, keeps an id of its own): tracks never cut, never switched.
    What the tracker's fragmentation costs.
``tag_chains``
    A prototype of identity across the tracker's cuts: fragments merged (relabelled) into
    chains along each tag before the matcher runs (:func:`tag_chain_tracklets`: each
    fragment with at least 40 valid moments and a cost <= ``c_th``, a link to a fragment
    that ended at most ``chain_gap_s`` earlier within the chain gate, only where that
    predecessor is the one such fragment and it has no other such successor, chains of
    evidence >= 60), and every row the unmerged run masked as ``tracklet_rival`` still
    masked.
``online`` / ``online_person_ids``
    The online run (``--online``, delay 0: causal tracklets and filtered tag states), and
    the same on the online tracklets with person ids.
``ideal``
    Offline, both ideal at once: the ``true_tags`` tag tracks (a fresh noise draw) and
    the ``person_ids`` tracklets. What the matcher's own rules leave.
``online_true_tags`` / ``online_ideal``
    Online (delay 0) with those tag tracks, on the online tracklets and on the online
    tracklets with person ids: with both ideal, the recall the online rules themselves
    allow (each track's first ``min_common_moments`` and ``min_evidence``, the rival
    and staleness rules).
``ideal_depth`` / ``online_ideal_depth``
    ``ideal`` / ``online_ideal`` with, moreover, every head-method ground position moved
    along the line from the camera by its person's own range ratio (true over estimated
    horizontal distance from the camera, the median over the person's rows): the depth
    bias of a head wider or narrower than the calibrated ``head_width_m``, the same over
    a person's whole track (so the time average of the cost does not shrink it), taken
    away by an oracle.

Each prints ``recall_<variant>`` and ``mis_<variant>`` (means over all scenes),
``max_mis_<variant>`` (largest per-case mean) and ``min_case_recall_<variant>`` (smallest
per-case mean recall); ``detected``'s "recall" is its share (its "mis" 0).

    .venv/bin/python benchmarks/identification_limits.py [--seeds 2] [--workers 2]
        [--config run_config.json]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from identification import CASES, prepare_scene, run_jobs  # noqa: E402
from optincam.config import RunConfig  # noqa: E402
from optincam.evaluation.metrics import (  # noqa: E402
    evaluate_identities,
    gt_head_boxes,
    match_boxes_per_frame,
)
from optincam.io.calibration import Calibration  # noqa: E402
from optincam.io.recording import load_recording  # noqa: E402
from optincam.io.tables import (  # noqa: E402
    Detections,
    GroundTruth,
    Identities,
    TagTracks,
    Tracklets,
)
from optincam.matching.costs import compute_costs  # noqa: E402
from optincam.matching.matcher import end_positions, evidence, plausible_links  # noqa: E402
from optincam.pipeline import (  # noqa: E402
    load_nlos_detector,
    make_identities,
    make_tag_tracks,
    make_tracklets,
)
from optincam.sim.scene import TagTruth  # noqa: E402

VARIANTS = ("detected", "row_oracle", "online_row_oracle", "run", "filtered_tags", "true_nlos",
            "true_tags", "tracklet_oracle", "online_tracklet_oracle", "person_ids",
            "tag_chains", "online", "online_person_ids", "ideal", "ideal_depth",
            "online_true_tags", "online_ideal", "online_ideal_depth")


class _TrueNlos:
    """An 'NLoS detector' that returns the simulator's labels (a feature column)."""

    feature_names = ["__nlos_true"]
    threshold = 0.5

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        return np.asarray(X[:, 0], float)


def tracklet_oracle(tracklets: Tracklets, gt: GroundTruth, min_rows: int = 20) -> Identities:
    """Every tracklet of ``min_rows`` rows or more revealed with its majority person's tag."""
    m = match_boxes_per_frame(tracklets.frame, tracklets.xyxy, gt.frame, gt.xyxy, 0.5,
                              tracklets.head_xyxy, gt_head_boxes(gt))
    pid = np.where(m >= 0, gt.person_id[np.maximum(m, 0)], "")
    tag_of_row = np.where(m >= 0, gt.tag_id[np.maximum(m, 0)], "")
    tag = np.full(len(tracklets), "", dtype=object)
    for tid in np.unique(tracklets.track_id):
        r = np.flatnonzero(tracklets.track_id == tid)
        p = pid[r][pid[r] != ""]
        if len(r) < min_rows or len(p) == 0:
            continue
        major = Counter(p.tolist()).most_common(1)[0][0]
        tag[r] = tag_of_row[r][pid[r] == major][0]
    return Identities(frame=tracklets.frame, t_s=tracklets.t_s, track_id=tracklets.track_id,
                      xyxy=tracklets.xyxy, tag_id=tag,
                      confidence=np.where(tag != "", 1.0, 0.0))


def detected_share(detections: Detections, gt: GroundTruth) -> tuple[float, float]:
    """(share of the carriers' ground-truth boxes some detection matches, share of the
    carriers' unmatched boxes less than half visible)."""
    carrier = gt.tag_id != ""
    hit = np.zeros(len(gt), bool)
    for cls, gt_boxes in (("person", gt.xyxy), ("head", gt_head_boxes(gt))):
        d = detections.class_name == cls
        hit |= match_boxes_per_frame(gt.frame, gt_boxes, detections.frame[d],
                                     detections.xyxy[d], 0.5) >= 0
    missed = carrier & ~hit
    vis = np.asarray(gt.visible, float) if gt.visible is not None else np.ones(len(gt))
    return (float(hit[carrier].mean()) if carrier.any() else float("nan"),
            float((vis[missed] < 0.5).mean()) if missed.any() else float("nan"))


def depth_oracle_tracklets(tracklets: Tracklets, gt: GroundTruth, centre_xy_m: np.ndarray
                           ) -> Tracklets:
    """Head-method ground positions moved along the line from the camera (at
    ``centre_xy_m``) by their person's median true / estimated range ratio."""
    m = match_boxes_per_frame(tracklets.frame, tracklets.xyxy, gt.frame, gt.xyxy, 0.5,
                              tracklets.head_xyxy, gt_head_boxes(gt))
    head = np.asarray(tracklets.ground_method) == "head"
    v = tracklets.xy_world_m - centre_xy_m
    r_est = np.linalg.norm(v, axis=1)
    r_true = np.linalg.norm(gt.xy_world_m[np.maximum(m, 0)] - centre_xy_m, axis=1)
    pid = np.where(m >= 0, gt.person_id[np.maximum(m, 0)], "")
    ok = (m >= 0) & head & np.isfinite(r_est) & (r_est > 0)
    ratio = np.ones(len(tracklets))
    for p in np.unique(pid[ok]):
        sel = ok & (pid == p)
        ratio[(pid == p) & head] = np.median(r_true[sel] / r_est[sel])
    return replace(tracklets, xy_world_m=centre_xy_m + v * ratio[:, None])


def person_id_tracklets(tracklets: Tracklets, gt: GroundTruth) -> Tracklets:
    """The tracklets with each row's id replaced by its true person's (rows matching no
    one, and all but the first row of one person in a frame, keep ids of their own)."""
    m = match_boxes_per_frame(tracklets.frame, tracklets.xyxy, gt.frame, gt.xyxy, 0.5,
                              tracklets.head_xyxy, gt_head_boxes(gt))
    _, person = np.unique(gt.person_id, return_inverse=True)
    own = int(person.max(initial=0)) + 1 + np.arange(len(tracklets))
    new = np.where(m >= 0, person[np.maximum(m, 0)], own)
    key = new * (int(tracklets.frame.max(initial=0)) + 1) + tracklets.frame
    _, first = np.unique(key, return_index=True)
    dup = np.ones(len(new), bool)
    dup[first] = False
    new = np.where(dup, own, new)
    return replace(tracklets, track_id=new.astype(tracklets.track_id.dtype))


def tag_chain_tracklets(tags: TagTracks, tracklets: Tracklets, calib: Calibration,
                        run: RunConfig, min_moments: int = 40, min_evidence: float = 60.0
                        ) -> Tracklets:
    """Tracklets whose fragments are relabelled into chains along the tags (see the module
    docstring, ``tag_chains``); the greediest chains (most evidence) first, each fragment in
    one chain at most."""
    mc = run.matching
    c_th = calib.matching.c_th
    pc = compute_costs(tags, tracklets, calib.matching.u_th, min_common=1,
                       default_ground_var_m2=mc.default_ground_var_m2,
                       max_interp_gap_s=mc.max_interp_gap_s, smoothed=mc.smoothed_tags,
                       velocity_sd_mps=mc.velocity_sd_mps, velocity_half_s=mc.velocity_half_s)
    K, J = pc.cost.shape
    first_xy, last_xy = end_positions(tracklets, pc.row_track, J)
    start, end = pc.start_s, pc.end_s
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(pc.cost) & (pc.cost <= c_th) & (pc.n_common >= min_moments)
    ev = np.where(ok, evidence(pc.cost, pc.n_common, c_th), 0.0)

    # unique links between plausible fragments, in the order their successors start
    lp, lj, valid = plausible_links(start, end, ok, mc.chain_gap_s, first_xy, last_xy,
                                    mc.chain_jump_m, mc.chain_speed_mps, unique=True)
    o = np.argsort(start[lj], kind="stable")
    lp, lj, valid = lp[o], lj[o], valid[:, o]
    best, pred = ev.copy(), np.full((K, J), -1)
    for i in range(K):
        for p, j in zip(lp[valid[i]].tolist(), lj[valid[i]].tolist(), strict=True):
            if best[i, p] > 0:
                best[i, j] = ev[i, j] + best[i, p]
                pred[i, j] = p
    label = np.arange(J)
    used = np.zeros(J, bool)
    ends = [(best[i, j], i, j) for i in range(K) for j in range(J)
            if pred[i, j] >= 0 and best[i, j] >= min_evidence]
    for _, i, j in sorted(ends, reverse=True):
        path, x = [], j
        while x >= 0:
            path.append(x)
            x = int(pred[i, x])
        if used[path].any():
            continue
        used[path] = True
        label[path] = path[-1]
    new = np.asarray(pc.track_ids)[label][pc.row_track]
    return replace(tracklets, track_id=new.astype(tracklets.track_id.dtype))


def true_tag_tracks(truth: TagTruth, rng: np.random.Generator, sd_m: float = 0.3
                    ) -> TagTracks:
    n = len(truth)
    xyz = truth.xyz_world_m + np.column_stack([rng.normal(0, sd_m, (n, 2)), np.zeros(n)])
    return TagTracks(t_s=truth.t_s, tag_id=truth.tag_id, xyz_world_m=xyz,
                     cov_xy_m2=np.broadcast_to(np.eye(2) * sd_m ** 2, (n, 2, 2)).copy(),
                     nlos=np.zeros(n, np.int64))


def run_case(args: tuple) -> tuple[tuple[int, int], dict[str, tuple[float, float]]]:
    n_people, n_tags, seed, seconds, tmp, config_path = args
    with tempfile.TemporaryDirectory(dir=tmp) as work:
        rec_dir = Path(work) / "rec"
        rng, _ = prepare_scene(n_people, n_tags, seed, seconds, rec_dir)
        calib = Calibration.from_json(rec_dir / "calibration.json")
        rec = load_recording(rec_dir)
        gt = GroundTruth.from_csv(rec_dir / "gt.csv")
        truth = TagTruth.from_csv(rec_dir / "tags_gt.csv")
        detector = load_nlos_detector(calib)
    run = RunConfig.from_json(config_path) if config_path else RunConfig()
    tracklets = make_tracklets(rec, calib, run)
    tags = make_tag_tracks(rec, calib, run, detector)
    out: dict[str, tuple[float, float]] = {}

    def score_on(ids: Identities, trk: Tracklets, ceiling: str | None = None
                 ) -> tuple[float, float]:
        """(recall, misidentification); with ``ceiling``, also records the run's
        ``recall_ceiling`` (the row oracle) under that name."""
        ev = evaluate_identities(ids, gt, tracklets=trk)
        if ceiling is not None:
            out[ceiling] = (float(ev["recall_ceiling"]), 0.0)
        return float(ev["recall"]), float(ev["misidentification_rate"])

    def score(ids: Identities) -> tuple[float, float]:
        return score_on(ids, tracklets)

    detected, undetected_half = detected_share(rec.detections, gt)
    out["detected"] = (detected, 0.0)
    base = make_identities(tags, tracklets, calib, run, False)
    out["run"] = score_on(base, tracklets, ceiling="row_oracle")
    unsmoothed = replace(run, matching=replace(run.matching, smoothed_tags=False))
    out["filtered_tags"] = score(make_identities(tags, tracklets, calib, unsmoothed, False))
    u = rec.uwb
    feats = dict(u.features)
    feats["__nlos_true"] = np.nan_to_num(np.asarray(u.nlos_true, float))
    rec_true = replace(rec, uwb=replace(u, features=feats))
    tags_nlos = make_tag_tracks(rec_true, calib, run, _TrueNlos())
    out["true_nlos"] = score(make_identities(tags_nlos, tracklets, calib, run, False))
    out["true_tags"] = score(make_identities(true_tag_tracks(truth, rng), tracklets, calib,
                                             run, False))
    out["tracklet_oracle"] = score(tracklet_oracle(tracklets, gt))
    chained = make_identities(tags, tag_chain_tracklets(tags, tracklets, calib, run), calib,
                              run, False)
    rival = base.extra["mask_reason"] == "tracklet_rival"
    chained = replace(chained, track_id=tracklets.track_id,
                      tag_id=np.where(rival, "", chained.tag_id).astype(object),
                      confidence=np.where(rival, 0.0, chained.confidence))
    out["tag_chains"] = score(chained)
    by_person = person_id_tracklets(tracklets, gt)
    out["person_ids"] = score_on(make_identities(tags, by_person, calib, run, False),
                                 by_person)
    on = replace(run, online=replace(run.online, delay_s=0.0))
    on_tracklets = make_tracklets(rec, calib, on, online=True)
    on_tags = make_tag_tracks(rec, calib, on, detector, online=True)
    out["online"] = score_on(make_identities(on_tags, on_tracklets, calib, on, True),
                             on_tracklets, ceiling="online_row_oracle")
    out["online_tracklet_oracle"] = score_on(tracklet_oracle(on_tracklets, gt), on_tracklets)
    on_person = person_id_tracklets(on_tracklets, gt)
    out["online_person_ids"] = score_on(make_identities(on_tags, on_person, calib, on, True),
                                        on_person)
    # Ideal inputs (drawn last, so the variants above keep their draws): near-true tag
    # positions and tracks relabelled by person, offline; online the near-true tags on
    # the online tracklets, then also relabelled (what the matcher's own rules leave).
    ideal_tags = true_tag_tracks(truth, rng)
    out["ideal"] = score_on(make_identities(ideal_tags, by_person, calib, run, False),
                            by_person)
    out["online_true_tags"] = score_on(make_identities(ideal_tags, on_tracklets, calib, on,
                                                       True), on_tracklets)
    out["online_ideal"] = score_on(make_identities(ideal_tags, on_person, calib, on, True),
                                   on_person)
    centre = np.asarray(calib.camera.centre_world_m, float)[:2]
    by_person_d = depth_oracle_tracklets(by_person, gt, centre)
    out["ideal_depth"] = score_on(make_identities(ideal_tags, by_person_d, calib, run, False),
                                  by_person_d)
    on_person_d = depth_oracle_tracklets(on_person, gt, centre)
    out["online_ideal_depth"] = score_on(make_identities(ideal_tags, on_person_d, calib, on,
                                                         True), on_person_d)
    out["undetected_visible_below_half"] = (undetected_half, 0.0)
    return (n_people, n_tags), out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=2, help="scenes per case (default 2)")
    p.add_argument("--seconds", type=float, default=60.0, help="scene length (default 60)")
    p.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    p.add_argument("--config", type=Path, default=None,
                   help="a run configuration file (as for optincam run --config)")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    cfg = str(args.config.resolve()) if args.config else None
    with tempfile.TemporaryDirectory() as tmp:
        jobs = [(n, k, 3000 + 97 * n + 13 * k + s, args.seconds, tmp, cfg)
                for n, k in CASES for s in range(args.seeds)]
        results = run_jobs(run_case, jobs, args.workers)
    by_case: dict[tuple[int, int], list[dict]] = {}
    for key, r in results:
        by_case.setdefault(key, []).append(r)
    print("| people | tags | " + " | ".join(VARIANTS) + " |")
    print("| --- | --- | " + " | ".join("---" for _ in VARIANTS) + " |")
    for (n, k), rs in by_case.items():
        cells = [f"{np.mean([r[v][0] for r in rs]):.2f} / {np.mean([r[v][1] for r in rs]):.1%}"
                 for v in VARIANTS]
        print(f"| {n} | {k} | " + " | ".join(cells) + " |")
    for v in VARIANTS:
        rec = [r[v][0] for rs in by_case.values() for r in rs]
        mis = [r[v][1] for rs in by_case.values() for r in rs]
        case_mis = [np.mean([r[v][1] for r in rs]) for rs in by_case.values()]
        print(f"recall_{v}: {np.mean(rec):.4f}")
        print(f"mis_{v}: {np.mean(mis):.4f}")
        print(f"max_mis_{v}: {max(case_mis):.4f}")
        case_rec = [np.mean([r[v][0] for r in rs]) for rs in by_case.values()]
        print(f"min_case_recall_{v}: {min(case_rec):.4f}")
    half = [r["undetected_visible_below_half"][0] for rs in by_case.values() for r in rs]
    print(f"undetected_visible_below_half: {np.nanmean(half):.4f}")
    print(f"seconds: {time.perf_counter() - t0:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
