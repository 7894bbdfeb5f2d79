"""Swap one stage: your own object masks instead of popesfm's detector.

    python examples/custom_stage.py images/ obj.png OUT --source-masks their_masks/

popesfm finds the object in every photo with its detector (segment, retrieve the prompted object). Give
``reconstruct`` a folder of masks instead (``masks=``) and that stage is replaced: each photo's mask is read
from ``MASKS/NAME`` (or ``MASKS/STEM.png``), an 8-bit image where non-zero is the object, same size as the
photo; ``MASKS/PROMPT_NAME``, when present (a PNG prompt), masks the prompt too. Everything after detection (matching on
the object's pixels, registration, bundle adjustment) is unchanged.

``segment()`` below is the stage to replace with your own: a green screen, rembg, SAM 2, a CAD render...
Here it reads the masks another tool wrote (``--source-masks``; any image format, soft or 0/1 values),
binarises them, keeps the largest connected region and fills its holes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from popesfm import ReconstructConfig, reconstruct

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp"}


def segment(image: np.ndarray, name: str, source: Path) -> np.ndarray | None:
    """The object's mask in ``image`` (H, W, 3 uint8 BGR) as (H, W) bool, or None when it is not seen.

    Replace this body with your own segmentation.
    """
    hits = [p for p in source.glob(Path(name).stem + ".*") if p.suffix.lower() in IMAGE_SUFFIXES]
    if not hits:
        return None
    soft = cv2.imread(str(hits[0]), cv2.IMREAD_GRAYSCALE)
    if soft is None:
        return None
    if soft.shape != image.shape[:2]:
        soft = cv2.resize(soft, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_LINEAR)
    binary = (soft >= max(1, int(soft.max()) // 2)).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    if n < 2:
        return None
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    region = (labels == largest).astype(np.uint8)
    contours, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(region)
    cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
    return filled.astype(bool)


def write_masks(images: Path, prompt: Path, source: Path, masks: Path) -> int:
    """Run :func:`segment` on every photo (and the prompt) and write popesfm's mask folder; returns the count."""
    masks.mkdir(parents=True, exist_ok=True)
    written = 0
    for path in sorted([*images.iterdir(), prompt]):
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        mask = None if image is None else segment(image, path.name, source)
        if mask is None:  # no mask file: popesfm reports the view as failed with that reason
            print(f"{path.name}: no mask")
            continue
        # a photo's mask may be called STEM.png; the prompt's must have the prompt's own (PNG) name
        if path == prompt and path.suffix.lower() != ".png":
            continue
        cv2.imwrite(str(masks / (path.stem + ".png")), mask.astype(np.uint8) * 255)
        written += 1
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("images", type=Path, help="folder of photos of the object")
    ap.add_argument("prompt", type=Path, help="a tight image of the object")
    ap.add_argument("out", type=Path, help="output folder (new, or one written by popesfm)")
    ap.add_argument("--source-masks", type=Path, required=True, help="masks written by another tool")
    ap.add_argument("--masks-dir", type=Path, default=None, help="where to write popesfm's masks (OUT.masks)")
    ap.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy of the photos (COLMAP pixel convention)")
    ap.add_argument("--prompt-intrinsics", default=None, help="fx,fy,cx,cy of the prompt image")
    ap.add_argument("--overwrite", action="store_true", help="replace an earlier run in OUT")
    args = ap.parse_args(argv)

    masks = args.masks_dir or args.out.with_name(args.out.name + ".masks")
    print(f"wrote {write_masks(args.images, args.prompt, args.source_masks, masks)} masks to {masks}")
    result = reconstruct(
        args.images,
        args.prompt,
        args.out,
        ReconstructConfig(),
        intrinsics=args.intrinsics,
        prompt_intrinsics=args.prompt_intrinsics,
        masks=masks,
        overwrite=args.overwrite,
    )
    for view in result.report["views"]:
        print(f"{view['name']}: {view['status']}")
    print(f"registered {result.num_registered}/{result.num_views} views")
    return 0 if result.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
