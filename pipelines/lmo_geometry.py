"""How well-posed is two-view relative pose on LM-O objects?  Why two-view pose does not beat the identity.

Takes the detector out of the question (the target crop is the GT ``bbox_visib``, enlarged 30 %, like
``pipelines/lmo.py``'s ``oracle-crop`` row; the masks are the GT boxes) and asks what the geometry can do with
the matches of an offline matcher:

* ``identity``: the constant R = I;
* ``essential``: popesfm's two-view estimator (:func:`popesfm.geometry.twoview.relative_pose`, defaults:
  MAGSAC++ essential matrix, rotation-only / homography degeneracy handling), on all matches;
* ``essential, thr x px``: the same with the inlier threshold given in *original-frame* pixels (the crops are
  upscaled, so a crop-pixel threshold is stricter than it looks);
* ``essential on GT-consistent matches``: the matches whose Sampson error under the GT relative pose is below
  ``--gt-px`` original pixels, i.e. perfect outlier rejection: the best any correspondence + essential-matrix
  method can do with these matches;
* ``MAP, identity prior``: robust Sampson cost plus a Gaussian prior on the rotation around identity
  (``--prior-deg``): does shrinking towards the trivial answer help?

Also reported: the share of matches consistent with the GT (median per pair), how often the estimated
pose explains the GT-consistent matches *better* than the GT pose itself (the problem is ill-conditioned:
the data cannot tell the right rotation from a wrong one), and the GT rotation split in the object-centred
frame (each camera virtually rotated so that the ray through the object's box centre is its optical axis):
the in-plane part (roll about that axis, well observed by matches) and the out-of-plane part (the change of
viewing direction, which a narrow field of view on a small object leaves ambiguous).

Pose convention: ``X_b = R X_a + t`` (camera a = prompt, camera b = target, OpenCV axes).

Example::

    python -m pipelines.lmo_geometry --out out/lmo_geometry.md
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from .datasets import SHARED, load_lmo, make_pairs, prompt_crop, symmetric_rotation_error


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def sampson_px(R: np.ndarray, t: np.ndarray, xa: np.ndarray, xb: np.ndarray, f: float) -> np.ndarray:
    """Sampson error (pixels at focal ``f``) of normalised homogeneous points ``xa``, ``xb`` (N, 3) under
    ``X_b = R X_a + t``."""
    E = _skew(np.asarray(t, float) / (np.linalg.norm(t) + 1e-12)) @ R
    Ex, Etx = xa @ E.T, xb @ E
    num = np.sum(xb * Ex, 1)
    den = Ex[:, 0] ** 2 + Ex[:, 1] ** 2 + Etx[:, 0] ** 2 + Etx[:, 1] ** 2
    return f * num / np.sqrt(den + 1e-18)


def _align_z(c: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the direction ``c`` to the optical axis (0, 0, 1)."""
    from scipy.spatial.transform import Rotation

    c = np.asarray(c, float) / np.linalg.norm(c)
    v = np.cross(c, [0.0, 0.0, 1.0])
    s = np.linalg.norm(v)
    if s < 1e-12:
        return np.eye(3)
    return Rotation.from_rotvec(v / s * np.arctan2(s, c[2])).as_matrix()


def gt_split(pair, K_a: np.ndarray, K_b: np.ndarray) -> tuple[float, float]:
    """(in-plane, out-of-plane) degrees of the GT rotation in the object-centred virtual cameras."""
    from scipy.spatial.transform import Rotation

    ca = np.linalg.inv(K_a) @ np.r_[(pair.box_a[:2] + pair.box_a[2:]) / 2, 1.0]
    cb = np.linalg.inv(K_b) @ np.r_[(pair.box_b[:2] + pair.box_b[2:]) / 2, 1.0]
    rv = Rotation.from_matrix(_align_z(cb) @ pair.R_gt @ _align_z(ca).T).as_rotvec()
    return abs(float(np.degrees(rv[2]))), float(np.degrees(np.linalg.norm(rv[:2])))


def map_identity_prior(xa: np.ndarray, xb: np.ndarray, f: float, sigma_px: float, prior_deg: float) -> np.ndarray:
    """Rotation minimising a Cauchy-robust Sampson cost plus ``|rotvec|^2 / prior^2`` (t free, unit)."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    s_r = np.radians(prior_deg)

    def res(p):
        R = Rotation.from_rotvec(p[:3]).as_matrix()
        r = sampson_px(R, p[3:], xa, xb, f) / sigma_px
        return np.r_[np.sqrt(np.log1p(r**2)), p[:3] / s_r]

    best = None
    for t0 in ([1, 0, 0], [0, 1, 0], [0, 0, 1]):
        r = least_squares(res, np.r_[np.zeros(3), t0], max_nfev=300)
        if best is None or r.cost < best.cost:
            best = r
    return Rotation.from_rotvec(best.x[:3]).as_matrix()


def run(data_root: Path, matcher: str, protocols: list[str], gt_px: float, prior_deg: float, log=print) -> dict:
    from popesfm.crop import make_crop
    from popesfm.detect import Detector
    from popesfm.geometry.twoview import TwoViewConfig, relative_pose
    from popesfm.io import load_image
    from popesfm.pose import PoseConfig, load_models

    data = load_lmo(data_root / "lmo")
    cfg = PoseConfig()
    cfg.models.matcher = matcher
    models = load_models(cfg)
    det = Detector(models, cfg.detect)
    rows = []
    t_start = time.perf_counter()
    for proto in protocols:
        for pair in make_pairs(data, proto, 1, None, seed=0):
            f_orig = float(data.K[pair.frame_b][0, 0])
            crop = prompt_crop(data, pair)
            target = load_image(data.image_path(pair.frame_b))
            ba = crop.from_full(pair.box_a.reshape(2, 2)).ravel()
            pm = np.zeros(crop.image.shape[:2], bool)
            x0, y0, x1, y1 = np.round(ba).astype(int)
            pm[max(y0, 0) : y1, max(x0, 0) : x1] = True
            pc = det.prepare_prompt(crop.image, crop.K, pm)
            tm = np.zeros(target.shape[:2], bool)
            x0, y0, x1, y1 = np.round(pair.box_b).astype(int)
            tm[max(y0, 0) : y1, max(x0, 0) : x1] = True
            tc = make_crop(
                target,
                pair.box_b,
                K=data.K[pair.frame_b],
                size=cfg.detect.crop_size,
                mask=tm,
                enlarge=cfg.detect.crop_enlarge,
            )
            m = det._match(pc, tc.image, tc.mask)
            k0, k1, K0, K1 = m.kpts0, m.kpts1, pc.K, tc.K
            err = {"identity": symmetric_rotation_error(data, pair, np.eye(3))}
            row = {
                "protocol": proto,
                "id": pair.id,
                "obj": pair.obj_id,
                "angle_gt": pair.angle_gt,
                "matches": len(k0),
                "err": err,
            }
            row["gt_inplane"], row["gt_outplane"] = gt_split(pair, data.K[pair.frame_a], data.K[pair.frame_b])

            def e_of(res, pair=pair):
                return symmetric_rotation_error(data, pair, res.R) if res.R is not None else 90.0

            scale = K1[0, 0] / f_orig  # crop pixels per original pixel
            if len(k0) >= 8:
                xa = np.c_[k0, np.ones(len(k0))] @ np.linalg.inv(K0).T
                xb = np.c_[k1, np.ones(len(k1))] @ np.linalg.inv(K1).T
                err["essential"] = e_of(relative_pose(k0, k1, K0, K1, TwoViewConfig()))
                for thr in (1.0, 4.0):
                    err[f"essential, thr {thr:g} px"] = e_of(
                        relative_pose(k0, k1, K0, K1, TwoViewConfig(max_error_px=thr * scale))
                    )
                e_gt = np.abs(sampson_px(pair.R_gt, pair.t_gt, xa, xb, f_orig))
                good = e_gt < gt_px
                row["gt_consistent"] = float(good.mean())
                if good.sum() >= 8:
                    r = relative_pose(
                        k0[good], k1[good], K0, K1, TwoViewConfig(max_error_px=gt_px * scale, detect_degenerate=False)
                    )
                    err["essential on GT-consistent matches"] = e_of(r)
                    if r.R is not None:
                        e_est = np.abs(sampson_px(r.R, r.t, xa[good], xb[good], f_orig))
                        row["est_fits_better"] = bool(np.mean(e_est**2) < np.mean(e_gt[good] ** 2))
                err["MAP, identity prior"] = symmetric_rotation_error(
                    data, pair, map_identity_prior(xa, xb, f_orig, 1.0, prior_deg)
                )
            rows.append(row)
            log(
                f"{pair.id} gt {pair.angle_gt:5.1f} matches {len(k0):4d} "
                + " ".join(f"{k.split(',')[0][:10]}={v:.0f}" for k, v in err.items())
                + f" ({time.perf_counter() - t_start:.0f} s)"
            )
    return {"rows": rows, "matcher": matcher, "gt_px": gt_px, "prior_deg": prior_deg}


METHODS = [
    "identity",
    "essential",
    "essential, thr 1 px",
    "essential, thr 4 px",
    "essential on GT-consistent matches",
    "MAP, identity prior",
]


def table(result: dict) -> str:
    rows = result["rows"]
    out = [
        f"Matcher `{result['matcher']}`, oracle crops (GT `bbox_visib`); GT-consistent = Sampson error < "
        f"{result['gt_px']:g} px (original pixels) under the GT pose; MAP prior sigma {result['prior_deg']:g} deg. "
        "A pair without a model counts 90 deg.",
        "",
    ]
    sets = [
        ("paper", lambda r: r["protocol"] == "paper"),
        ("wide, pairs < 90 deg", lambda r: r["protocol"] == "wide" and r["angle_gt"] < 90),
        ("wide, all", lambda r: r["protocol"] == "wide"),
    ]
    out.append("| pairs | n | method | median ° | Acc10 | Acc15 | Acc30 |")
    out.append("|---|---|---|---|---|---|---|")
    for name, sel in sets:
        rs = [r for r in rows if sel(r)]
        if not rs:
            continue
        for m in METHODS:
            e = np.array([r["err"].get(m, 90.0) for r in rs])
            out.append(
                f"| {name} | {len(rs)} | {m} | {np.median(e):.1f} | {np.mean(e < 10):.2f} | "
                f"{np.mean(e < 15):.2f} | {np.mean(e < 30):.2f} |"
            )
    out.append("")
    for name, sel in sets[:2]:
        rs = [r for r in rows if sel(r)]
        gc = [r["gt_consistent"] for r in rs if "gt_consistent" in r]
        fb = [r["est_fits_better"] for r in rs if "est_fits_better" in r]
        if gc:
            out.append(
                f"- {name}: median share of matches consistent with the GT pose {np.median(gc):.2f}; the "
                f"pose estimated from the GT-consistent matches explains them better than the GT pose in "
                f"{np.mean(fb):.0%} of {len(fb)} pairs; GT rotation in the object-centred frame: median "
                f"in-plane {np.median([r['gt_inplane'] for r in rs]):.1f} deg, out-of-plane "
                f"{np.median([r['gt_outplane'] for r in rs]):.1f} deg (identity's error: "
                f"{np.median([r['err']['identity'] for r in rs]):.1f} deg)."
            )
    out.append("")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=str(SHARED))
    ap.add_argument("--matcher", default="xfeat-star")
    ap.add_argument("--protocol", default="paper,wide")
    ap.add_argument("--gt-px", type=float, default=2.0)
    ap.add_argument("--prior-deg", type=float, default=20.0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if not (Path(args.data) / "lmo").is_dir():
        print(f"error: no LM-O data under {args.data}", file=sys.stderr)
        return 2
    res = run(
        Path(args.data),
        args.matcher,
        [p for p in args.protocol.split(",") if p],
        args.gt_px,
        args.prior_deg,
        log=lambda s: print(s, flush=True),
    )
    text = table(res)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
