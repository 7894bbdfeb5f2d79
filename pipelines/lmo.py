"""Two-view promptable pose on LINEMOD-Occluded (POPE protocol) and the POPE demo pair.

Rerunnable benchmark: writes a markdown table (``--out``) and per-pair JSON (``--json``).  Per-pair results
are cached in ``--cache`` (JSON lines), so an interrupted run continues where it stopped and a rerun only
recomputes what its options change.

Methods (rows of the tables):

* ``full``: the POPE method (``popesfm.estimate_pose``): guided SAM proposals -> global retrieval top-K
  -> re-rank by the fraction of confident matches -> essential matrix / degeneracy handling.
* ``global-only``: the paper's ablation: top-1 of the global retrieval, no re-rank (computed from the same
  detection run as ``full``: the top-1 is always among the re-ranked crops).
* ``whole-image``: no detection, the prompt matched against the whole target (the paper's "LoFTR" row).
* ``identity``: the constant prediction R = I (the trivial baseline every number must beat).
* ``oracle-crop`` (diagnostic, ``--oracle``): the GT ``bbox_visib`` of the target as the detection (mask:
  SAM's answer to that box), to separate detection errors from matching/geometry errors.

Metrics (per object and overall): median rotation error (smallest over the object's symmetries; a failure
counts 90 deg), Acc10/15/30, the share of pairs answered ``ok``, the share of ``ok`` answers within 30 deg
(precision of what the tool claims), retrieval accuracy (chosen box IoU with GT ``bbox_visib`` > 0.5),
seconds per pair and per stage.  For the wide protocol also the pairs under 90 deg.

Example (default: 1 pair per bin per object = 48 paper + 44 wide pairs)::

    python -m pipelines.lmo --out out/lmo.md --json out/lmo.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from .datasets import (
    OBJECTS,
    ROOT,
    SHARED,
    LmoData,
    LmoPair,
    box_iou,
    load_lmo,
    make_pairs,
    prompt_crop,
    symmetric_rotation_error,
)

METHODS = ("full", "global-only", "whole-image", "identity")
PAPER_ROWS = [  # POPE paper, LINEMOD (all objects; LM-O is its harder, occluded subset)
    ("POPE (paper, LINEMOD)", 15.731, 0.770, 0.483),
    ("LoFTR whole-image (paper, LINEMOD)", 33.036, 0.562, 0.324),
    ("Gen6D (paper, LINEMOD)", 44.855, 0.364, 0.096),
]


# ------------------------------------------------------------------------------------------ running
def _cfg_key(cfg: Any, extra: str) -> str:
    blob = json.dumps(asdict(cfg), sort_keys=True, default=str) + extra
    return hashlib.blake2b(blob.encode(), digest_size=6).hexdigest()


class Cache:
    """Per-pair results in a JSON-lines file: key -> row."""

    def __init__(self, path: Path | None):
        self.path = path
        self.rows: dict[str, dict] = {}
        if path is not None and path.exists():
            for line in path.read_text().splitlines():
                try:
                    r = json.loads(line)
                    self.rows[r["key"]] = r
                except (json.JSONDecodeError, KeyError):
                    continue

    def get(self, key: str) -> dict | None:
        return self.rows.get(key)

    def put(self, row: dict) -> None:
        self.rows[row["key"]] = row
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with self.path.open("a") as f:
                f.write(json.dumps(row) + "\n")


def _row(method: str, pair: LmoPair, data: LmoData, res, seconds: dict[str, float]) -> dict:
    R = None if res is None or res.R is None else np.asarray(res.R)
    ok = res is not None and res.ok
    err = symmetric_rotation_error(data, pair, R if ok else None)
    err_any = symmetric_rotation_error(data, pair, R) if R is not None else 90.0
    box = None if res is None or res.box is None else [float(v) for v in res.box]
    return {
        "method": method,
        "id": pair.id,
        "obj": pair.obj_id,
        "bin": pair.bin,
        "angle_gt": pair.angle_gt,
        "status": "ok" if ok else "failed",
        "reason": "" if res is None else res.reason,
        "err": err,
        "err_unfiltered": err_any,
        "R": None if R is None else R.tolist(),
        "box": box,
        "iou": None if box is None else box_iou(np.asarray(box), pair.box_b),
        "num_matches": 0 if res is None else int(res.num_matches),
        "num_inliers": 0 if res is None else int(res.num_inliers),
        "model": "" if res is None else res.model,
        "seconds": {k: round(float(v), 4) for k, v in seconds.items()},
    }


def run_pairs(
    pairs: list[LmoPair], data: LmoData, methods: list[str], cfg, cache: Cache, oracle: bool, log=print
) -> list[dict]:
    """Run every method on every pair (cached); returns the rows."""
    from popesfm.detect import Detector
    from popesfm.io import load_image
    from popesfm.pose import load_models, pose_from_detection

    models = None
    key_full = _cfg_key(cfg, "full")
    key_whole = _cfg_key(cfg, "whole")
    key_oracle = _cfg_key(cfg, "oracle")
    rows: list[dict] = []
    t_start = time.perf_counter()
    for n, pair in enumerate(pairs):
        todo = []
        for m in methods:
            k = {"full": key_full, "global-only": key_full, "whole-image": key_whole, "identity": "id"}[m]
            if cache.get(f"{m}:{k}:{pair.id}") is None:
                todo.append(m)
        if oracle and cache.get(f"oracle-crop:{key_oracle}:{pair.id}") is None:
            todo.append("oracle-crop")
        if todo and any(m != "identity" for m in todo):
            if models is None:
                models = load_models(cfg)
            crop = prompt_crop(data, pair)
            target = load_image(data.image_path(pair.frame_b))
            Kp, Kt = crop.K, data.K[pair.frame_b]
        if "identity" in todo:

            class _Id:
                R = np.eye(3)
                ok = True
                reason = ""
                box = None
                num_matches = num_inliers = 0
                model = "identity"

            cache.put({"key": f"identity:id:{pair.id}", **_row("identity", pair, data, _Id(), {"total": 0.0})})
        if "full" in todo or "global-only" in todo:
            import copy

            dcfg = copy.deepcopy(cfg.detect)
            dcfg.mode = "full"
            det = Detector(models, dcfg)
            t0 = time.perf_counter()
            d = det.detect(crop.image, None, target, Kp, Kt)
            t_det = time.perf_counter() - t0
            res = pose_from_detection(d, Kp, Kt, cfg)
            secs = dict(res.seconds)
            secs["total"] = t_det + secs.get("pose", 0.0)
            cache.put({"key": f"full:{key_full}:{pair.id}", **_row("full", pair, data, res, secs)})
            if d.ok and d.proposals:
                top1 = int(np.argmax([p["global"] for p in d.proposals]))
                g = pose_from_detection(d, Kp, Kt, cfg, candidate=top1)
                gs = {k: v for k, v in g.seconds.items()}
                # the global-only method would match only the top-1 crop: one re-rank match instead of top_k
                nre = max(1, sum(p["criterion"] is not None for p in d.proposals))
                gs["rerank"] = d.seconds.get("rerank", 0.0) / nre
                gs["total"] = secs["total"] - d.seconds.get("rerank", 0.0) + gs["rerank"]
            else:
                g, gs = res, secs
            cache.put({"key": f"global-only:{key_full}:{pair.id}", **_row("global-only", pair, data, g, gs)})
        if "whole-image" in todo:
            import copy

            dcfg = copy.deepcopy(cfg.detect)
            dcfg.mode = "whole-image"
            det = Detector(models, dcfg)
            t0 = time.perf_counter()
            d = det.detect(crop.image, None, target, Kp, Kt)
            res = pose_from_detection(d, Kp, Kt, cfg)
            secs = dict(res.seconds)
            secs["total"] = time.perf_counter() - t0
            cache.put({"key": f"whole-image:{key_whole}:{pair.id}", **_row("whole-image", pair, data, res, secs)})
        if "oracle-crop" in todo:
            res, secs = _oracle(models, cfg, crop, target, Kp, Kt, pair)
            cache.put({"key": f"oracle-crop:{key_oracle}:{pair.id}", **_row("oracle-crop", pair, data, res, secs)})
        for m in list(methods) + (["oracle-crop"] if oracle else []):
            k = {
                "full": key_full,
                "global-only": key_full,
                "whole-image": key_whole,
                "identity": "id",
                "oracle-crop": key_oracle,
            }[m]
            rows.append(cache.get(f"{m}:{k}:{pair.id}"))
        if todo:
            el = time.perf_counter() - t_start
            last = {r["method"]: round(r["err"], 1) for r in rows[-len(methods) - int(oracle) :]}
            log(f"[{n + 1}/{len(pairs)}] {pair.id} gt {pair.angle_gt:.1f} err {last} ({el:.0f} s)")
    return rows


def _oracle(models, cfg, crop, target, Kp, Kt, pair):
    """Pose from the GT box as the detection (diagnostic)."""
    from popesfm.crop import make_crop
    from popesfm.detect import Detection, Detector
    from popesfm.pose import pose_from_detection

    det = Detector(models, cfg.detect)
    t0 = time.perf_counter()
    pc = det.prepare_prompt(crop.image, Kp, None)
    mask = models.segmenter.segment(target, box=pair.box_b).mask
    tc = make_crop(target, pair.box_b, K=Kt, size=cfg.detect.crop_size, mask=mask, enlarge=cfg.detect.crop_enlarge)
    m = det._match(pc, tc.image, tc.mask)
    d = Detection("ok", box=pair.box_b.copy(), mask=mask, crop=tc, prompt_crop=pc, matches=m)
    res = pose_from_detection(d, Kp, Kt, cfg)
    return res, {"total": time.perf_counter() - t0}


# ------------------------------------------------------------------------------------------ metrics
def summarize(rows: list[dict]) -> dict[str, Any]:
    if not rows:
        return {"n": 0}
    e = np.array([r["err"] for r in rows], float)
    ok = np.array([r["status"] == "ok" for r in rows])
    eu = np.array([r["err_unfiltered"] for r in rows], float)
    ious = [r["iou"] for r in rows]
    secs: dict[str, list[float]] = {}
    for r in rows:
        for k, v in r["seconds"].items():
            secs.setdefault(k, []).append(v)
    return {
        "n": len(rows),
        "median": float(np.median(e)),
        "acc10": float(np.mean(e < 10)),
        "acc15": float(np.mean(e < 15)),
        "acc30": float(np.mean(e < 30)),
        "ok": float(ok.mean()),
        "ok_prec30": float(np.mean(eu[ok] < 30)) if ok.any() else float("nan"),
        "retrieval": None if all(i is None for i in ious) else float(np.mean([(i or 0) > 0.5 for i in ious])),
        "seconds": float(np.mean(secs.get("total", [0.0]))),
        "stages": {k: float(np.mean(v)) for k, v in secs.items() if k != "total"},
    }


def _fmt(x, nd=2):
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "–"
    return f"{x:.{nd}f}"


def tables(rows: list[dict], protocol: str, methods: list[str]) -> str:
    lines = []
    by_m = {m: [r for r in rows if r["method"] == m] for m in methods}
    # "any answer": the estimate whatever its status (a failed detection still counts 90 deg): what the
    # calibrated failure costs in median / accuracy and gains in precision
    for m in ("full", "oracle-crop"):
        if m in by_m:
            name = f"{m}, any answer"
            by_m[name] = [
                {**r, "err": r["err_unfiltered"], "status": "ok" if r["R"] is not None else "failed"} for r in by_m[m]
            ]
            methods = list(methods) + [name]
    lines.append(f"**{protocol} protocol**, {len(by_m[methods[0]])} pairs")
    lines.append("")
    lines.append("| method | median ° | Acc10 | Acc15 | Acc30 | ok | ok within 30° | retrieval | s/pair |")
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for m in methods:
        s = summarize(by_m[m])
        lines.append(
            f"| {m} | {_fmt(s['median'], 1)} | {_fmt(s['acc10'])} | {_fmt(s['acc15'])} | {_fmt(s['acc30'])} | "
            f"{_fmt(s['ok'])} | {_fmt(s['ok_prec30'])} | {_fmt(s['retrieval'])} | {_fmt(s['seconds'], 1)} |"
        )
    if protocol == "paper":
        for name, med, a30, a15 in PAPER_ROWS:
            lines.append(f"| {name} | {med:.1f} | – | {a15:.2f} | {a30:.2f} | – | – | – | – |")
    if protocol == "wide":
        lines.append("")
        lines.append("Wide pairs under 90°:")
        lines.append("")
        lines.append("| method | n | median ° | Acc15 | Acc30 | ok within 30° |")
        lines.append("|---|---|---|---|---|---|")
        for m in methods:
            s = summarize([r for r in by_m[m] if r["angle_gt"] < 90])
            lines.append(
                f"| {m} | {s['n']} | {_fmt(s.get('median'), 1)} | {_fmt(s.get('acc15'))} | "
                f"{_fmt(s.get('acc30'))} | {_fmt(s.get('ok_prec30'))} |"
            )
    lines.append("")
    lines.append("Per object (median ° / Acc15 / Acc30):")
    lines.append("")
    lines.append("| object | " + " | ".join(methods) + " |")
    lines.append("|---|" + "---|" * len(methods))
    for obj, name in OBJECTS.items():
        cells = []
        for m in methods:
            s = summarize([r for r in by_m[m] if r["obj"] == obj])
            cells.append("–" if s["n"] == 0 else f"{s['median']:.1f} / {s['acc15']:.2f} / {s['acc30']:.2f}")
        lines.append(f"| {obj} {name} | " + " | ".join(cells) + " |")
    lines.append("")
    stage_rows = [m for m in methods if m != "identity" and "any answer" not in m]
    if stage_rows:
        names = sorted({k for m in stage_rows for k in summarize(by_m[m]).get("stages", {})})
        lines.append("Seconds per stage (mean per pair):")
        lines.append("")
        lines.append("| method | " + " | ".join(names) + " | total |")
        lines.append("|---|" + "---|" * (len(names) + 1))
        for m in stage_rows:
            s = summarize(by_m[m])
            lines.append(
                f"| {m} | " + " | ".join(_fmt(s["stages"].get(k), 2) for k in names) + f" | {_fmt(s['seconds'], 2)} |"
            )
        lines.append("")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ demo
def run_demo(root: Path, cfg, methods: list[str]) -> list[dict]:
    """The POPE authors' demo pair: rotation error per method (GT 24.7 deg)."""
    from popesfm.detect import Detector
    from popesfm.io import load_image
    from popesfm.pose import load_models, pose_from_detection

    meta = json.loads((root / "meta.json").read_text())
    Kp = np.asarray(meta["prompt"]["K"], float)
    Kt = np.asarray(meta["target"]["K"], float)
    Kp[:2, 2] += 0.5  # pixel centres at integers -> COLMAP convention
    Kt[:2, 2] += 0.5
    R_gt = np.asarray(meta["T_prompt_to_target_cam"], float)[:3, :3]
    prompt = load_image(root / "prompt.png")
    target = load_image(root / "target.png")
    models = load_models(cfg)
    out = []

    from popesfm.geometry.rotations import rotation_difference_deg

    def err(R):
        return rotation_difference_deg(R, R_gt)

    for m in methods:
        if m == "identity":
            out.append({"method": m, "err": err(np.eye(3)), "status": "ok", "seconds": 0.0})
            continue
        import copy

        dcfg = copy.deepcopy(cfg.detect)
        dcfg.mode = "whole-image" if m == "whole-image" else "full"
        t0 = time.perf_counter()
        d = Detector(models, dcfg).detect(prompt, None, target, Kp, Kt)
        cand = None
        if m == "global-only" and d.ok and d.proposals:
            cand = int(np.argmax([p["global"] for p in d.proposals]))
        res = pose_from_detection(d, Kp, Kt, cfg, candidate=cand)
        out.append(
            {
                "method": m,
                "status": res.status,
                "reason": res.reason,
                "err": err(res.R) if (res.ok and res.R is not None) else 90.0,
                "err_unfiltered": err(res.R) if res.R is not None else None,
                "box": None if res.box is None else [round(float(v), 1) for v in res.box],
                "num_inliers": res.num_inliers,
                "seconds": time.perf_counter() - t0,
            }
        )
    return out


# ------------------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=str(SHARED), help="the shared data folder (with lmo/ and pope_demo/)")
    ap.add_argument("--protocol", default="paper,wide", help="paper, wide or both (comma-separated)")
    ap.add_argument("--pairs-per-bin", type=int, default=1)
    ap.add_argument("--objects", default=",".join(str(o) for o in OBJECTS), help="BOP object ids")
    ap.add_argument("--seed", type=int, default=0, help="seed of the pair draw")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--oracle", action="store_true", help="add the oracle-crop diagnostic row")
    ap.add_argument("--matcher", default=None)
    ap.add_argument("--descriptor", default=None)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--no-demo", action="store_true", help="skip the POPE demo pair")
    ap.add_argument("--out", default=None, help="markdown results file")
    ap.add_argument("--json", default=None, help="per-pair results (JSON)")
    ap.add_argument(
        "--cache", default=str(ROOT / "out" / "lmo_cache.jsonl"), help="per-pair cache (JSON lines); '' disables"
    )
    args = ap.parse_args(argv)

    from popesfm.config import apply_overrides
    from popesfm.pose import PoseConfig

    cfg = PoseConfig()
    cfg.models.device = args.device
    if args.matcher:
        cfg.models.matcher = args.matcher
    if args.descriptor:
        cfg.models.descriptor = args.descriptor
    apply_overrides(cfg, args.overrides)
    data_root = Path(args.data)
    data = load_lmo(data_root / "lmo")
    methods = [m for m in args.methods.split(",") if m]
    objects = [int(o) for o in args.objects.split(",") if o]
    cache = Cache(Path(args.cache) if args.cache else None)
    md = [
        f"Matcher `{cfg.models.matcher}`, descriptor `{cfg.models.descriptor}`, segmenter "
        f"`{cfg.models.segmenter}`, device `{args.device}`; overrides: {args.overrides or 'none'}.",
        "",
    ]
    all_rows: dict[str, list[dict]] = {}
    t0 = time.perf_counter()
    for proto in [p for p in args.protocol.split(",") if p]:
        pairs = make_pairs(data, proto, args.pairs_per_bin, objects, seed=args.seed)
        print(f"{proto}: {len(pairs)} pairs", flush=True)
        rows = run_pairs(pairs, data, methods, cfg, cache, args.oracle, log=lambda s: print(s, flush=True))
        all_rows[proto] = rows
        md.append(tables(rows, proto, methods + (["oracle-crop"] if args.oracle else [])))
    demo = None
    if not args.no_demo and (data_root / "pope_demo").is_dir():
        demo = run_demo(data_root / "pope_demo", cfg, methods)
        md.append("**POPE demo pair** (GT rotation 24.7°):")
        md.append("")
        md.append("| method | status | rotation error ° | box | inliers | s |")
        md.append("|---|---|---|---|---|---|")
        for r in demo:
            md.append(
                f"| {r['method']} | {r['status']} | {r['err']:.1f}"
                + (
                    f" (unfiltered {r['err_unfiltered']:.1f})"
                    if r.get("err_unfiltered") is not None and r["status"] != "ok"
                    else ""
                )
                + f" | {r.get('box')} | {r.get('num_inliers', '–')} | {r['seconds']:.1f} |"
            )
        md.append("")
    md.append(f"Wall time of this run: {time.perf_counter() - t0:.0f} s (cached pairs are not recomputed).")
    text = "\n".join(md)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(
            json.dumps({"config": asdict(cfg), "rows": all_rows, "demo": demo}, indent=1, default=str)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
