"""MobileSAM's TinyViT image encoder run more cheaply with the same weights (used by
:class:`popesfm.models.segment.SamSegmenter`).

* :class:`CanvasTinyViT`: the encoder on a smaller square canvas than SAM's 1024 (``encoder_canvas``).
* :class:`StemCropTinyViT`: SAM's 1024 canvas with the convolution stem and first stage run only where the
  image is (exact).
"""

from __future__ import annotations

from typing import Any

from ..config import SAM_EMBED_STRIDE, SAM_INPUT_SIZE


class CanvasTinyViT:
    """TinyViT (MobileSAM's image encoder) with the same weights on a smaller square canvas.

    Every spatial size inside TinyViT follows from its input side (a stride-4 stem, then stages at 1/8 and
    1/16 with windowed attention, padded to whole windows), except two constants: each stage's stored
    ``input_resolution`` (used to reshape token sequences) and the 64x64 reshape before the neck.  A copy
    of the encoder with those scaled to ``side`` runs the same computation on an image padded to
    ``side`` x ``side`` instead of 1024 x 1024; the embedding has ``side / 16`` cells per side and cell
    (i, j) covers the same input pixels as in SAM's 64x64 one, so prompts, the decoder's crop of the image's
    cells and the dense positional encoding are unchanged.  Only cells next to the padding differ slightly
    (their windows and convolutions see zeros where SAM sees encoded padding).
    """

    def __init__(self, encoder: Any, side: int, long_side: int):
        import copy

        if side % 64 or side < long_side:
            raise ValueError(
                f"segmenter encoder_canvas must be a multiple of 64 and >= input_long_side ({long_side}), got {side}"
            )
        full = int(getattr(encoder, "img_size", SAM_INPUT_SIZE))
        enc = copy.deepcopy(encoder)
        for m in enc.modules():
            for attr in ("input_resolution", "patches_resolution"):
                r = getattr(m, attr, None)
                if isinstance(r, (tuple, list)) and len(r) == 2:
                    setattr(m, attr, tuple(int(v) * side // full for v in r))
        enc.img_size = side
        self.encoder = enc.eval()
        self.canvas = side
        self.cells = side // SAM_EMBED_STRIDE

    def __call__(self, x):
        return _tinyvit_tail(self.encoder, self.encoder.patch_embed(x), 0, self.cells)


def _tinyvit_tail(encoder: Any, x, first_layer: int, cells: int):
    """TinyViT's forward from ``layers[first_layer]`` on: the remaining stages, then the token sequence as a
    ``cells`` x ``cells`` grid through the neck (as ``TinyViT.forward_features``, whose grid is fixed at 64)."""
    for layer in encoder.layers[first_layer:]:
        x = layer(x)
    b, _, c = x.shape
    return encoder.neck(x.view(b, cells, cells, c).permute(0, 3, 1, 2))


class StemCropTinyViT:
    """MobileSAM's TinyViT on SAM's 1024x1024 canvas, with the convolution stem and first stage computed
    only where the image is.

    ``patch_embed`` (two stride-2 3x3 convolutions) and ``layers[0]`` (two MBConv blocks with 3x3 depthwise
    convolutions, then a PatchMerging with a stride-2 3x3 depthwise convolution) are convolutions only: the
    stage-1 cell covering input pixels [8i, 8i + 8) sees pixels [8i - 15, 8i + 15] (stem 4i +- 3 at 1/4,
    +-2 from the two MBConvs, then 2i +- 1 at the merge).  SAM's input is the resized image at the top-left
    and zeros elsewhere, so a cell whose receptive field lies in the zeros equals the same cell of a blank
    canvas, computed once.  The image plus two ``margin`` bands (whole 32-px blocks) is run for real; its
    cells up to one margin short of that crop's border are kept, the rest come from the blank canvas.  With
    ``margin`` >= 16 the kept cells never see the crop's border and the others see only zeros, so the
    windowed-attention stages and the neck get exactly SAM's stage-1 input (tests compare with the whole
    canvas).
    """

    RECEPTIVE_PX = 16  # the smallest margin that keeps the result exact (see above)

    def __init__(self, encoder: Any, margin: int):
        if margin < self.RECEPTIVE_PX:
            raise ValueError(f"segmenter stem_margin must be 0 or >= {self.RECEPTIVE_PX} px, got {margin}")
        self.encoder = encoder
        self.margin = int(margin)
        self._blank: dict[tuple, Any] = {}

    def _stem(self, x):
        return self.encoder.layers[0](self.encoder.patch_embed(x))

    def __call__(self, x, image_hw: tuple[int, int]):
        """``x``: SAM's normalised, zero-padded (1, 3, 1024, 1024) input; ``image_hw``: the resized image's
        size inside it (top-left).  Returns the (1, 256, 64, 64) embedding."""
        import torch

        e = self.encoder
        side = x.shape[-1]
        m = self.margin
        sh, sw = (min(side, -(-(v + 2 * m) // 32) * 32) for v in image_hw)
        if sh * sw > 0.6 * side * side:  # little to save
            return e(x)
        key = (x.dtype, x.device, side)
        blank = self._blank.get(key)
        if blank is None:
            blank = self._stem(torch.zeros_like(x))
            self._blank[key] = blank
        c = blank.shape[-1]
        g = side // 8
        y = self._stem(x[:, :, :sh, :sw]).reshape(1, sh // 8, sw // 8, c)
        kh = sh // 8 if sh == side else (sh - m) // 8  # cells whose receptive field lies inside the crop
        kw = sw // 8 if sw == side else (sw - m) // 8
        out = blank.reshape(1, g, g, c).clone()
        out[:, :kh, :kw] = y[:, :kh, :kw]
        return _tinyvit_tail(e, out.reshape(1, g * g, c), 1, side // SAM_EMBED_STRIDE)
