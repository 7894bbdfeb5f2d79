"""`popesfm demo`'s rerun rules: resume an interrupted reconstruction made with the same options, start it
again when the options changed, reuse a finished one.  The reconstruction itself is replaced by a recorder
(the real one is covered by tests/test_reconstruct.py and the README's demo command)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from popesfm.cli import main


@pytest.fixture()
def recorded(monkeypatch):
    import popesfm.sfm.pipeline as pipeline
    from popesfm.sfm.run import ReconstructError

    calls = []

    def fake_reconstruct(images, prompt, out, cfg, **kw):
        calls.append({"out": out, "cfg": cfg, **kw})
        raise ReconstructError("stopped by the test")

    monkeypatch.setattr(pipeline, "reconstruct", fake_reconstruct)
    return calls


def _interrupted_recon(recon, settings: dict) -> None:
    """An OUT/recon as an interrupted run leaves it: marked, cached matches, settings.json, an unfinished report."""
    from popesfm.sfm.outdir import claim_output

    claim_output(recon).release()
    (recon / "cache" / "matches").mkdir(parents=True)
    np.savez(recon / "cache" / "matches" / "a__b.npz", kpts0=np.zeros((0, 2)))
    (recon / "cache" / "settings.json").write_text(json.dumps(settings))
    (recon / "report.json").write_text(json.dumps({"finished": False}))


def _demo(out, *extra):
    return CliRunner().invoke(main, ["demo", "--out", str(out), "--views", "3", *extra])


def test_demo_resumes_or_restarts_an_interrupted_reconstruction(tmp_path, recorded):
    out = tmp_path / "demo"
    r = _demo(out)  # a fresh folder: generates the scene, reconstructs from scratch
    assert r.exit_code == 1 and "stopped by the test" in r.output, r.output
    assert (out / "scene" / "gt.json").is_file()
    assert recorded[-1]["resume"] is False and recorded[-1]["overwrite"] is False
    from popesfm.sfm.resume import cache_settings
    from popesfm.synthetic import load_gt

    gt = load_gt(out / "scene")
    fmt = lambda K: ",".join(str(float(x)) for x in (K[0][0], K[1][1], K[0][2], K[1][2]))  # noqa: E731
    same = cache_settings(recorded[-1]["cfg"], None, fmt(gt["images"][0]["K"]), fmt(gt["prompt"]["K"]))
    _interrupted_recon(out / "recon", same)
    r = _demo(out)  # same options: continue from the cache
    assert recorded[-1]["resume"] is True and recorded[-1]["overwrite"] is False, r.output
    r = _demo(out, "--set", "mapper.crop_size=512")  # other options: the cache is not theirs
    assert "mapper.crop_size 640 -> 512" in r.output and "reconstructing again" in r.output, r.output
    assert recorded[-1]["resume"] is False and recorded[-1]["overwrite"] is True
    (out / "recon" / "report.json").write_text(json.dumps({"finished": True}))
    n = len(recorded)
    r = _demo(out)  # a finished reconstruction is reused, not recomputed (here its model is missing: one line)
    assert "reusing the finished reconstruction" in r.output and len(recorded) == n
    assert r.exit_code == 2 and "has no model yet" in r.output and "delete" in r.output, r.output
    assert not isinstance(r.exception, FileNotFoundError)


def test_demo_refuses_a_recon_folder_popesfm_did_not_make(tmp_path, recorded):
    out = tmp_path / "demo"
    (out / "recon").mkdir(parents=True)
    (out / "recon" / "notes.txt").write_text("mine")
    r = _demo(out)
    assert r.exit_code == 2 and "not a popesfm output folder" in r.output and not recorded, r.output
    assert (out / "recon" / "notes.txt").read_text() == "mine"
