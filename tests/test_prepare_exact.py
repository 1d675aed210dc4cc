"""``cogrobot data prepare --flow exact``: flow videos from recorded scene geometry, and episodes without it."""

from __future__ import annotations

import numpy as np
from click.testing import CliRunner

from cogrobot.cli import main
from cogrobot.data.episodes import write_episode
from cogrobot.data.geometry import write_episode_with_geometry
from cogrobot.data.store import load_normalizer, open_split, read_manifest
from cogrobot.data.synthetic import synthetic_episode, synthetic_geometry


def test_prepare_with_exact_flow_decodes_to_the_true_motion(tmp_path):
    eps = tmp_path / "eps"
    for i in range(2):
        write_episode_with_geometry(
            eps / f"ep{i}.hdf5",
            synthetic_episode(steps=9, size=16, cameras=("top",), seed=i),
            synthetic_geometry(9, 16),
        )
    write_episode(eps / "plain.hdf5", synthetic_episode(steps=9, size=16, cameras=("top",)))  # no geometry
    out = tmp_path / "prep"
    args = ["data", "prepare", str(eps), "--out", str(out), "--flow", "exact", "--size", "16", "--workers", "1"]
    sets = ["data.num_frames=5", "data.interval=2", "data.stride=4", "data.val_fraction=0", "data.min_motion=0"]
    res = CliRunner().invoke(main, args + [a for s in sets for a in ("--set", s)])
    assert res.exit_code == 0, res.output
    manifest = read_manifest(out)
    assert manifest["params"]["flow"]["type"] == "exact"
    bad = manifest["summary"]["bad"]
    assert [b["episode"] for b in bad] == ["plain"] and "--geometry" in bad[0]["error"]
    arrays, norm = open_split(out, "train"), load_normalizer(out)
    first = np.asarray(arrays["flow_video"][0])  # clip from step 0: frames 0, 2, 4, 6, 8
    flow = norm.decode(first, float(arrays["max_mag"][0]))
    # the square (rows 4:10, cols 4:9 at step 0) moves 15 * 0.02 * t / 1.2 = 0.25 t px right; the plane stays
    for i, t in enumerate((2, 4, 6, 8)):
        np.testing.assert_allclose(flow[i, 5:9, 5:8, 0], 0.25 * t, atol=0.03 * t + 0.02)
        assert np.abs(flow[i, 12:, :]).max() < 0.02
