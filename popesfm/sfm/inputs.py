"""Inputs of a reconstruction: the image folder and the prompt as :class:`~popesfm.sfm.views.View` objects
(header reads only: no pixels kept), their intrinsics (given, EXIF or a prior), duplicate and unreadable
files, warnings about inputs that work but probably not as meant, and digests of the input files (what a
resume checks).

Intrinsics ``K`` follow COLMAP's pixel convention (pixel centres at +0.5)."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io import (
    ImageError,
    Intrinsics,
    check_intrinsics,
    image_size,
    intrinsics_prior,
    list_image_entries,
    load_image,
    parse_intrinsics,
)
from .masks import user_mask_file
from .run import ReconstructError
from .views import View


@dataclass
class Inputs:
    """What :func:`read_inputs` found: the prompt, the usable views (file order), the files that cannot be
    used (report entries: name, status "failed", reason) and the warnings about the inputs."""

    images: Path
    prompt: View
    views: list[View]
    problems: list[dict] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    masks: Path | None = None  # a folder of the user's object masks (replaces detection)
    intrinsics: str | None = None  # --intrinsics, "fx,fy,cx,cy"
    prompt_intrinsics: str | None = None  # --prompt-intrinsics


def read_inputs(
    images: str | Path,
    prompt: str | Path,
    intrinsics: str | None = None,
    prompt_intrinsics: str | None = None,
    masks: str | Path | None = None,
) -> Inputs:
    """The inputs of a reconstruction, checked before anything is written: a :class:`ReconstructError`
    (code 2, one line) when they cannot make a reconstruction (no readable image, fewer than 2 views, a
    broken prompt, bad intrinsics, ``masks`` not a folder)."""
    images, prompt = Path(images), Path(prompt)
    try:
        p, views, problems = views_from_inputs(images, prompt, intrinsics, prompt_intrinsics)
    except (ImageError, ValueError) as exc:
        raise ReconstructError(str(exc), code=2) from None
    if masks is not None and not Path(masks).is_dir():
        raise ReconstructError(f"--masks: not a folder: {masks}", code=2)
    if not views:
        raise ReconstructError(
            f"none of the {len(problems)} image files in {images} can be read: "
            + "; ".join(f"{q['name']}: {q['reason']}" for q in problems[:3]),
            code=2,
        )
    if len(views) < 2:
        skipped = f" ({len(problems)} other file(s) skipped: {problems[0]['reason']})" if problems else ""
        raise ReconstructError(
            f"need at least 2 views to reconstruct, {images} has 1 usable image{skipped}; "
            f"for the pose of one view use `popesfm pose --prompt PROMPT --target VIEW`",
            code=2,
        )
    return Inputs(
        images,
        p,
        views,
        problems,
        input_warnings(p, views, prompt_intrinsics),
        Path(masks) if masks else None,
        intrinsics,
        prompt_intrinsics,
    )


def views_from_inputs(
    images_dir: Path, prompt_path: Path, intrinsics: str | None, prompt_intrinsics: str | None
) -> tuple[View, list[View], list[dict]]:
    """The prompt view and the image views (header reads only), plus per-file problems."""
    files, skipped = list_image_entries(images_dir)
    if not files:
        raise ImageError(
            f"no images (png, jpg, ...) in {images_dir}"
            + (f" ({len(skipped)} skipped: {skipped[0][0]}: {skipped[0][1]})" if skipped else "")
        )
    given = parse_intrinsics(intrinsics) if intrinsics else None
    problems: list[dict] = [{"name": n, "status": "failed", "reason": why} for n, why in skipped]
    views: list[View] = []
    sized: list[tuple[Path, int, int]] = []
    for p, dup in zip(files, duplicates(files)):
        if dup is not None:
            problems.append({"name": p.name, "status": "failed", "reason": f"duplicate of {dup} (identical file)"})
            continue
        try:
            w, h = image_size(p)
        except ImageError as exc:
            problems.append({"name": p.name, "status": "failed", "reason": str(exc)})
            continue
        sized.append((p, w, h))
    given_size = (0, 0)  # the image size --intrinsics belong to (set when they are given)
    if given is not None and sized:  # --intrinsics belong to the most common image size
        from collections import Counter

        given_size = Counter((w, h) for _, w, h in sized).most_common(1)[0][0]
        check_intrinsics(given, *given_size, "--intrinsics")
    for p, w, h in sized:
        intr = intrinsics_for_size(given, given_size, (w, h), p) if given is not None else intrinsics_prior(p, w, h)
        K = intr.K
        views.append(
            View(
                name=p.name,
                path=p,
                width=w,
                height=h,
                K=K,
                intrinsics_source=intr.source,
                camera_key=(w, h, round(K[0, 0], 3), round(K[1, 1], 3), round(K[0, 2], 3), round(K[1, 2], 3)),
            )
        )
        if given is not None and (w, h) != given_size:
            views[-1].info["intrinsics"] = (
                f"--intrinsics (for {given_size[0]}x{given_size[1]}) scaled to {w}x{h}"
                if intr.source == "given"
                else f"{intr.source} (--intrinsics are for {given_size[0]}x{given_size[1]})"
            )
    try:
        pw, ph = image_size(prompt_path)
        load_image(prompt_path)  # one image: read it whole now, so a corrupt prompt fails before OUT is made
    except ImageError as exc:
        raise ReconstructError(f"prompt: {exc}", code=2) from None
    if prompt_intrinsics:
        pintr = parse_intrinsics(prompt_intrinsics)
        check_intrinsics(pintr, pw, ph, "--prompt-intrinsics", crop=True)
        pK = pintr.K
        psrc = "given"
    else:
        # A prompt is usually a crop of a photo taken with a camera like the views': same focal length,
        # principal point at the crop's centre.
        f = float(np.median([v.K[0, 0] for v in views])) if views else 1.2 * max(pw, ph)
        pK = Intrinsics(f, f, pw / 2, ph / 2).K
        psrc = "views' focal, centred principal point"
    pname = prompt_path.name
    if any(v.name == pname for v in views):
        pname = "prompt_" + pname
    prompt = View(
        name=pname,
        path=prompt_path,
        width=pw,
        height=ph,
        K=pK,
        intrinsics_source=psrc,
        is_prompt=True,
        camera_key=("prompt",),
    )
    return prompt, views, problems


def input_warnings(prompt: View, views: list[View], prompt_intrinsics: str | None) -> list[str]:
    """Inputs that work but probably not as the user meant (logged, and kept in report.json)."""
    out = []
    long_views = float(np.median([max(v.width, v.height) for v in views]))
    if not prompt_intrinsics and max(prompt.width, prompt.height) > 1.5 * long_views:
        out.append(
            f"the prompt ({prompt.width}x{prompt.height}) is larger than the views (longer side "
            f"{long_views:.0f} px), so it is not a crop of a photo like them and its default focal length "
            f"(the views', {prompt.K[0, 0]:.0f} px) is probably wrong: pass --prompt-intrinsics"
        )
    sizes = sorted({(v.width, v.height) for v in views})
    if len(sizes) > 1:
        out.append(
            f"the views have {len(sizes)} image sizes ({', '.join(f'{w}x{h}' for w, h in sizes[:4])}"
            f"{', ...' if len(sizes) > 4 else ''}): one camera per size"
        )
    return out


def hash_file(h, path: Path) -> None:
    """Feed the bytes of ``path`` to the hashlib object ``h`` (in 1 MiB blocks)."""
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)


def duplicates(files: list[Path]) -> list[str | None]:
    """For each file, the name of an earlier byte-identical file, else None (only equal-sized files are hashed)."""
    import hashlib
    from collections import defaultdict

    by_size: dict[int, list[int]] = defaultdict(list)
    for i, p in enumerate(files):
        with contextlib.suppress(OSError):
            by_size[p.stat().st_size].append(i)
    out: list[str | None] = [None] * len(files)
    for idx in by_size.values():
        if len(idx) < 2:
            continue
        seen: dict[bytes, str] = {}
        for i in idx:
            h = hashlib.blake2b(digest_size=16)
            try:
                hash_file(h, files[i])
            except OSError:
                continue  # unreadable: reported when its header is read
            d = h.digest()
            if d in seen:
                out[i] = seen[d]
            else:
                seen[d] = files[i].name
    return out


def intrinsics_for_size(
    given: Intrinsics, given_size: tuple[int, int], size: tuple[int, int], path: Path
) -> Intrinsics:
    """``--intrinsics`` for a view of ``size``: as given for the most common size, scaled for the same camera at
    another resolution (same aspect ratio), else the prior of that size (one camera per size either way)."""
    (gw, gh), (w, h) = given_size, size
    if (w, h) == (gw, gh):
        return given
    sx, sy = w / gw, h / gh
    if abs(sx - sy) <= 0.01 * max(sx, sy):
        # as exact as the given ones (same camera): "given", so the mapper keeps them fixed like those
        return Intrinsics(given.fx * sx, given.fy * sy, given.cx * sx, given.cy * sy, source="given")
    return intrinsics_prior(path, w, h)


def input_digests(prompt: View, views: list[View], masks: Path | None) -> dict:
    """``{"prompt": digest, "views": {name: digest}}``: a SHA-1 of each input file's bytes (with its mask file's
    when ``masks`` is a folder holding one), so a resume can tell that the images are the same."""
    import hashlib

    def digest(v: View) -> str:
        h = hashlib.sha1()
        mask = None
        if masks is not None:  # the file detect_objects reads (the prompt's: its file name)
            mask = Path(masks) / Path(v.path).name if v.is_prompt else user_mask_file(Path(masks), v.name)
        for f in (Path(v.path), mask):
            if f is not None and f.is_file():
                hash_file(h, f)
        return h.hexdigest()[:16]

    return {"prompt": digest(prompt), "views": {v.name: digest(v) for v in views}}
