"""Two-view promptable pose (POPE): where is the camera of a target view relative to the prompt's camera?

    python examples/two_view_pose.py obj.png view.jpg
    python examples/two_view_pose.py obj.png view.jpg --prompt-K 600,600,256,256 --target-K 700,700,320,240

Prints R (3x3) and t with the convention ``X_target = R @ X_prompt + t``: a point in the prompt camera's
coordinates (OpenCV axes: x right, y down, z forward) mapped to the target camera's. ``t`` has unit norm
(two views fix the translation only up to scale) unless ``--object-size`` is given. Intrinsics follow
COLMAP's pixel convention (the top-left pixel's centre is at 0.5, 0.5); without them a default focal length
is assumed and the result says so.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from popesfm import PoseConfig, estimate_pose, load_models


def intrinsics(text: str | None) -> np.ndarray | None:
    """``"fx,fy,cx,cy"`` -> 3x3 K."""
    if text is None:
        return None
    fx, fy, cx, cy = (float(v) for v in text.split(","))
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("prompt", help="a tight image of the object")
    ap.add_argument("target", help="any image that shows the object")
    ap.add_argument("--prompt-K", default=None, help="fx,fy,cx,cy of the prompt image")
    ap.add_argument("--target-K", default=None, help="fx,fy,cx,cy of the target image")
    ap.add_argument("--object-size", type=float, default=None, help="the object's largest extent: metric t")
    ap.add_argument("--json", default=None, help="also write the result here")
    args = ap.parse_args(argv)

    config = PoseConfig(object_size=args.object_size)
    models = load_models(config)  # load once, reuse for many pairs
    res = estimate_pose(args.prompt, args.target, intrinsics(args.prompt_K), intrinsics(args.target_K), config, models)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res.to_json(), f, indent=1)
    if not res.ok:
        print(f"no pose: {res.reason}")
        return 1
    np.set_printoptions(precision=4, suppress=True)
    angle = np.degrees(np.arccos(np.clip((np.trace(res.R) - 1) / 2, -1, 1)))
    print(f"X_target = R @ X_prompt + t   ({res.num_inliers} of {res.num_matches} matches agree, {res.model})")
    print(f"R =\n{res.R}\nrotation angle {angle:.1f} deg")
    print(f"t = {np.ravel(res.t)}{'' if res.metric else '  (unit norm: direction only)'}")
    if res.reason:
        print(f"note: {res.reason}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
