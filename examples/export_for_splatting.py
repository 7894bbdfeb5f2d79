"""Reconstruct an object and export it for Gaussian splatting / NeRF: nerfstudio's transforms.json + a PLY.

    python examples/export_for_splatting.py images/ obj.png OUT --to splat/
    ns-train splatfacto --data splat/nerfstudio

The reconstruction resumes the run in OUT when there is one (a finished run is reused as it is), so the
export can be repeated with other options without reconstructing again. TO/nerfstudio/transforms.json holds
camera-to-world matrices in OpenGL axes (the exporter converts from popesfm's ``cam_from_world``, OpenCV
axes), the object masks, and ``ply_file_path`` naming the point cloud that seeds splatfacto's Gaussians;
TO/ply/points.ply is the same coloured cloud for other tools (docs/formats.md).
"""

from __future__ import annotations

import argparse
import json

from popesfm import ReconstructConfig, reconstruct
from popesfm.export import export_output


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("images", help="folder of photos of the object")
    ap.add_argument("prompt", help="a tight image of the object")
    ap.add_argument("out", help="popesfm output folder (reused when it holds the same run)")
    ap.add_argument("--to", required=True, help="export folder (new or empty): TO/nerfstudio and TO/ply")
    ap.add_argument("--masks", default=None, help="folder of object masks, same names as the images")
    ap.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy of the photos (COLMAP pixel convention)")
    ap.add_argument("--prompt-intrinsics", default=None, help="fx,fy,cx,cy of the prompt image")
    ap.add_argument("--object-size", type=float, default=None, help="the object's diameter in metres (metric units)")
    ap.add_argument(
        "--frame",
        default="canonical",
        choices=("prompt", "canonical"),
        help="export frame: the prompt camera's, or centred on the object (default)",
    )
    args = ap.parse_args(argv)

    result = reconstruct(
        args.images,
        args.prompt,
        args.out,
        ReconstructConfig(),
        intrinsics=args.intrinsics,
        prompt_intrinsics=args.prompt_intrinsics,
        masks=args.masks,
        resume=True,
    )
    print(f"registered {result.num_registered}/{result.num_views} views")
    if not result.ok:
        return 1
    summary = export_output(
        result.out_dir, ["nerfstudio", "ply"], args.to, frame=args.frame, object_size=args.object_size
    )
    for fmt, info in summary.items():
        print(f"{fmt}: {json.dumps(info, default=str)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
