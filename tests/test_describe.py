"""Global descriptors: unit-norm output, invariances, ranking a target above distractors, masks, weights."""

from __future__ import annotations

import socket

import cv2
import numpy as np
import pytest

from popesfm.config import ModelConfig
from popesfm.crop import mask_box
from popesfm.models import describe as D
from popesfm.models import segment as S
from popesfm.models import weights as W
from popesfm.models.segmenters import build_segmenter
from popesfm.models.weights import MissingWeightsError


@pytest.fixture(autouse=True)
def no_network(monkeypatch):
    def refuse(*a, **k):
        raise OSError("network disabled in tests")

    monkeypatch.setattr(socket.socket, "connect", refuse)


def _background(rng, h, w, base):
    g = cv2.resize(rng.normal(0, 1, (h // 8 + 1, w // 8 + 1, 3)), (w, h), interpolation=cv2.INTER_CUBIC)
    return np.clip(np.array(base) + 20 * g + rng.normal(0, 5, (h, w, 3)), 0, 255)


def _paint(img, kind, cx, cy, sx, sy, angle, rng):
    """Draw object ``kind`` into img (float) in place; returns its mask."""
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    c, s = np.cos(angle), np.sin(angle)
    u, v = ((xx - cx) * c + (yy - cy) * s) / sx, (-(xx - cx) * s + (yy - cy) * c) / sy
    if kind == "target":  # orange ellipse with dark diagonal stripes
        mask = u**2 + v**2 <= 1
        tex = np.where((np.sin(6 * u + 3 * v) > 0)[..., None], [235, 140, 30], [120, 40, 15])
    elif kind == "blue":  # blue-white checkered square
        mask = (np.abs(u) <= 1) & (np.abs(v) <= 1)
        tex = np.where(((np.floor(3 * u) + np.floor(3 * v)) % 2 == 0)[..., None], [40, 60, 200], [230, 230, 240])
    elif kind == "green":  # smooth green ellipse
        mask = u**2 + v**2 <= 1
        tex = np.array([60, 170, 70]) + 0 * u[..., None]
    else:  # purple triangle-ish with dots
        mask = (v >= -1) & (v <= 1) & (np.abs(u) <= (1 - v) / 2)
        tex = np.where((np.sin(9 * u) * np.sin(9 * v) > 0.3)[..., None], [150, 40, 160], [240, 220, 60])
    img[mask] = tex[mask] + rng.normal(0, 4, (int(mask.sum()), 3))
    return mask


def scene(seed=0, h=240, w=320):
    """Target at one pose plus three distractors; returns image, {name: mask}."""
    rng = np.random.default_rng(seed)
    img = _background(rng, h, w, (100, 100, 95))
    masks = {}
    for kind, cx, cy, sx, sy, a in (
        ("target", 90, 80, 40, 28, 0.3),
        ("blue", 230, 70, 30, 30, 0.1),
        ("green", 100, 180, 45, 30, -0.2),
        ("purple", 240, 175, 35, 40, 0.0),
    ):
        masks[kind] = _paint(img, kind, cx, cy, sx, sy, a, rng)
    return np.clip(img, 0, 255).astype(np.uint8), masks


def prompt_crop(seed=1):
    """The target seen in another 'view': other size, angle and background; returns crop, mask."""
    rng = np.random.default_rng(seed)
    img = _background(rng, 120, 140, (150, 130, 160))
    m = _paint(img, "target", 70, 60, 55, 40, -0.5, rng)
    return np.clip(img, 0, 255).astype(np.uint8), m


@pytest.fixture(scope="module")
def seg():
    W.set_explicit(None)
    return build_segmenter(
        "mobilesam", ModelConfig(device="cpu"), params=S.SegmenterParams(points_per_side=6, input_long_side=512)
    )


def _rank_target(desc):
    img, masks = scene()
    names = list(masks)
    cands = desc.embed_regions(img, [masks[n] for n in names])
    crop, cm = prompt_crop()
    q = desc.embed([crop], [cm])[0]
    sims = cands @ q
    return names[int(np.argmax(sims))], sims


def _check_unit(e, n):
    assert e.dtype == np.float32 and e.ndim == 2 and e.shape[0] == n
    assert np.allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize("name", ["color", "disk-pool"])
def test_crop_descriptors(name):
    desc = D.build_descriptor(name, ModelConfig(device="cpu"))
    crop, cm = prompt_crop()
    e = desc.embed([crop, crop.copy()], [cm, cm])
    _check_unit(e, 2)
    assert e[0] @ e[1] == pytest.approx(1.0, abs=1e-5)
    best, sims = _rank_target(desc)
    assert best == "target", sims
    # masks are honoured: the masked descriptor ignores the background ...
    other_bg = prompt_crop(seed=5)[0]
    other_bg[cm] = crop[cm]
    em = desc.embed([crop, other_bg], [cm, cm])
    eu = desc.embed([crop, other_bg])
    assert not np.allclose(em[0], eu[0], atol=1e-4)
    if name == "color":  # pixel-local: the background cannot leak in (DISK's receptive field sees it)
        assert em[0] @ em[1] > eu[0] @ eu[1] and em[0] @ em[1] > 0.95
    # ... and an empty mask means the whole crop
    assert np.allclose(desc.embed([crop], [np.zeros_like(cm)]), eu[:1], atol=1e-6)
    with pytest.raises(ValueError):
        desc.embed([crop], [cm[:10]])


def test_sam_pool(seg):
    desc = D.build_descriptor("sam-pool", ModelConfig(device="cpu"), segmenter=seg)
    img, masks = scene()
    e = desc.embed_regions(img, [masks["target"], masks["target"].copy(), masks["blue"]])
    _check_unit(e, 3)
    assert e[0] @ e[1] == pytest.approx(1.0, abs=1e-5)
    assert e[0] @ e[2] < 0.99
    best, sims = _rank_target(desc)
    assert best == "target", sims
    # region pooling with a box only (no mask) works too
    box = mask_box(masks["blue"])
    eb = desc.embed_regions(img, [None], [box])
    _check_unit(eb, 1)
    assert eb[0] @ e[2] > eb[0] @ e[0]


def test_pool_feature_map_weights():
    f = np.zeros((2, 3, 4), np.float32)
    f[0, 1, 2] = 1.0  # cell (1, 2) covers x in [20, 30), y in [10, 20) with stride 10
    f[1] = 1.0
    m = np.zeros((30, 40), bool)
    m[10:20, 20:30] = True
    assert np.allclose(D.pool_feature_map(f, 10.0, m), [1.0, 1.0])
    m[:] = False
    m[10:20, 25:35] = True  # half in cell (1, 2), half in (1, 3)
    assert np.allclose(D.pool_feature_map(f, 10.0, m), [0.5, 1.0])
    tiny = np.zeros((30, 40), bool)
    tiny[14, 24] = True  # smaller than a cell: the cell under it
    assert np.allclose(D.pool_feature_map(f, 10.0, tiny)[0], 1.0)


def test_combination_and_registry():
    a = D.build_descriptor("color", ModelConfig(device="cpu"))
    b = D.build_descriptor("disk-pool", ModelConfig(device="cpu"))
    ab = D.build_descriptor("color+disk-pool", ModelConfig(device="cpu"))
    crop, cm = prompt_crop()
    img, masks = scene()
    x = np.stack([crop[:100, :100], cv2.resize(crop, (100, 100))])
    ea, eb, eab = a.embed(list(x)), b.embed(list(x)), ab.embed(list(x))
    _check_unit(eab, 2)
    assert eab[0] @ eab[1] == pytest.approx(0.5 * (ea[0] @ ea[1] + eb[0] @ eb[1]), abs=1e-5)
    r = ab.embed_regions(img, [masks["target"]])
    _check_unit(r, 1)
    with pytest.raises(ValueError, match="unknown descriptor"):
        D.build_descriptor("nope")
    rows = D.available_backends()
    default = [r for r in rows if r["default"]]
    assert len(default) == 1 and default[0]["available"]
    assert default[0]["name"] == ModelConfig().descriptor == D.DEFAULT_DESCRIPTOR
    for r in rows:
        assert set(r) >= {"kind", "name", "default", "weights", "available", "source", "description"}
        assert r["kind"] == "descriptor"
    assert next(r for r in rows if r["name"] == "sam-pool")["available"]
    assert next(r for r in rows if r["name"] == "disk-pool")["available"]


# ------------------------------------------------------------------------------------ dinov2 (paper)
@pytest.fixture
def weights_dir(tmp_path, monkeypatch):
    env = tmp_path / "w"
    env.mkdir()
    monkeypatch.setenv("POPESFM_WEIGHTS_DIR", str(env))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    W.set_explicit(None)
    D._DINO_CACHE.clear()
    yield env
    W.set_explicit(None)
    D._DINO_CACHE.clear()


def test_dinov2_missing(weights_dir):
    with pytest.raises(MissingWeightsError) as ei:
        D.build_descriptor("dinov2", ModelConfig(device="cpu"))
    assert "dinov2_vits14_pretrain.pth" in str(ei.value) and "\n" not in str(ei.value)
    with pytest.raises(MissingWeightsError, match="download failed"):
        D.build_descriptor("dinov2", ModelConfig(device="cpu", allow_download=True))


def test_dinov2_official_checkpoint_roundtrip(weights_dir):
    import torch

    # a checkpoint in the official layout: 518-pixel grid (37 x 37 + 1 position tokens) and a mask_token
    src = D.build_dinov2_architecture(img_size=518)
    assert sum(p.numel() for p in src.parameters()) == pytest.approx(22.06e6, rel=0.01)  # ViT-S/14
    sd = {k: v.clone() for k, v in src.state_dict().items()}
    assert sd["pos_embed"].shape == (1, 1370, 384)
    sd["mask_token"] = torch.zeros(1, 384)
    with torch.no_grad():
        sd["blocks.3.ls1.gamma"].fill_(0.125)
    torch.save(sd, weights_dir / W.REGISTRY["dinov2-vits14"].filename)
    desc = D.build_descriptor("dinov2", ModelConfig(device="cpu"))
    m = desc.model
    assert torch.all(m.blocks[3].ls1.gamma == 0.125)
    assert torch.equal(m.blocks[0].attn.qkv.weight, sd["blocks.0.attn.qkv.weight"])
    assert m.pos_embed.shape == (1, 16 * 16 + 1, 384)  # resampled to the 224-pixel grid
    crop, cm = prompt_crop()
    e = desc.embed([crop, crop], [cm, None])
    _check_unit(e, 2)
    assert e.shape[1] == 384
    assert e[0] @ e[1] < 0.9999  # the mask changed the input
    # a checkpoint of another model: one-line error naming the file
    D._DINO_CACHE.clear()
    torch.save({"foo": torch.zeros(3)}, weights_dir / W.REGISTRY["dinov2-vits14"].filename)
    with pytest.raises(MissingWeightsError, match="dinov2"):
        D.build_descriptor("dinov2", ModelConfig(device="cpu"))
