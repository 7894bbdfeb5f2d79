"""Reconstruct one object from a folder of photos and a prompt image, with the Python API.

    python examples/reconstruct_object.py images/ obj.png OUT
    python examples/reconstruct_object.py images/ obj.png OUT --masks masks/ --intrinsics 600,600,320,240

Writes OUT/ (the pycolmap model in OUT/sparse, report.json, masks, points.ply; docs/formats.md) and prints
each view's status from the run's report. Poses are ``cam_from_world`` (OpenCV axes) with the prompt
camera at the identity: the world frame is the prompt camera's frame.
"""

from __future__ import annotations

import argparse

from popesfm import ReconstructConfig, reconstruct


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("images", help="folder of photos of the object")
    ap.add_argument("prompt", help="a tight image of the object (not one of the photos)")
    ap.add_argument("out", help="output folder (new, or one written by popesfm)")
    ap.add_argument("--masks", default=None, help="folder of object masks, same names as the images (no detector)")
    ap.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy of the photos (COLMAP pixel convention)")
    ap.add_argument("--prompt-intrinsics", default=None, help="fx,fy,cx,cy of the prompt image")
    ap.add_argument("--resume", action="store_true", help="continue an interrupted run in OUT")
    ap.add_argument("--overwrite", action="store_true", help="replace an earlier run in OUT")
    args = ap.parse_args(argv)

    config = ReconstructConfig()  # every field is what `--set section.key=value` reaches on the CLI
    result = reconstruct(
        args.images,
        args.prompt,
        args.out,
        config,
        intrinsics=args.intrinsics,
        prompt_intrinsics=args.prompt_intrinsics,
        masks=args.masks,
        resume=args.resume,
        overwrite=args.overwrite,
    )

    for view in result.report["views"]:
        reason = f" ({view['reason']})" if view.get("reason") else ""
        print(f"{view['name']}: {view['status']}{reason}")
    totals = result.report["totals"]
    print(
        f"registered {result.num_registered}/{result.num_views} views, {totals['points']} points; "
        f"model in {result.out_dir}"
    )

    rec = result.reconstruction  # pycolmap.Reconstruction
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        if image.has_pose:
            centre = image.projection_center()  # camera centre in the prompt camera's frame
            print(f"  {image.name}: centre {centre.round(3).tolist()}")
    return 0 if result.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
