"""The geometry check (python -m psmnet_core.experiments.demo) runs end to end and writes pictures that show what they should."""
from __future__ import annotations

import cv2
import numpy as np

from psmnet_core.experiments import demo
from psmnet_core.geometry import TopDownGrid


def test_synthetic_demo_writes_pngs_and_views_agree(tmp_path, capsys):
    out = tmp_path / "demo"
    assert demo.main(["--synthetic", "--width", "128", "--size", "64", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    for name, shape in (("pano_a.png", (64, 128, 3)), ("pano_b.png", (64, 128, 3)), ("topdown.png", (64, 3 * 64 + 12, 3))):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape == shape, name
        assert f"wrote {out / name}" in printed
    assert not list(out.glob(".*tmp*"))  # no temporary files left behind
    # the layout lines were drawn: the demo's colours appear on the panorama
    pano = cv2.cvtColor(cv2.imread(str(out / "pano_a.png")), cv2.COLOR_BGR2RGB).astype(int)
    assert (np.abs(pano - demo.COLOUR_A).sum(-1) < 60).sum() > 50


def test_synthetic_pair_e2p_and_cp2_agree_only_at_the_true_pose():
    pair = demo.synthetic_pair(256)
    agree = demo.floor_agreement(pair, TopDownGrid(96, 160.0))
    assert agree["pixels"] > 1000
    # measured at this size: 0.010 at the true pose, 0.115 (x + 0.3) and 0.129 (yaw + 10 deg)
    assert agree["true pose"] < 0.02
    assert agree["x + 0.3"] > 4 * agree["true pose"] and agree["yaw + 10 deg"] > 4 * agree["true pose"]


def test_zind_demo_pair(zind_sample_dir, tmp_path):
    pair = demo.load_zind_pair(zind_sample_dir, 256)
    assert pair.image_a.shape == (128, 256, 3) and pair.image_b.shape == (128, 256, 3)
    assert np.hypot(*pair.pose[:2]) >= 1.5
    assert pair.metres_per_unit is not None and abs(pair.metres_per_unit - 1.435) < 0.01
    paths = demo.run(pair, tmp_path, TopDownGrid(64, 160.0))
    assert [p.name for p in paths] == ["pano_a.png", "pano_b.png", "topdown.png"]
    assert all(p.stat().st_size > 1000 for p in paths)
