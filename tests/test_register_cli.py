"""``ghum-dr register`` end to end through ``ghum_dr.cli.main``: the batch mode over a scan
world (registered items, manifest, resume, ``--limit``) and a single scan that is not a
person (refused, exit code 1)."""
import json

import pytest
import trimesh

from ghum_dr.cli import main
from ghum_dr.register import RegistrationWarning
from ghum_dr.world import generate_world

BODY = "s000_00_body_neutral"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """One subject: a neutral body (~12 mm point spacing) and a left-hand close-up."""
    return generate_world(tmp_path_factory.mktemp("world"), subjects=1, poses=0, heads=0, hands=1, seed=5,
                          progress=False, body_spacing=0.012, head_spacing=0.004, hand_spacing=0.003)


@pytest.mark.slow
def test_batch_registers_world_items_and_resumes(world, tmp_path, capsys):
    out = tmp_path / "regs"
    command = ["register", "--world", str(world.root), "--model", "ghuml", "--no-detect",
               "--kinds", "body", "hand_l", "--out", str(out)]
    assert main(command + ["--limit", "1"]) == 0
    assert "1/2 items registered" in capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    assert list(manifest["items"]) == [BODY]
    entry = manifest["items"][BODY]
    # measured: ICP 1.01 mm, vertex error 2.76 mm, 0.06 % of the scan uncovered
    assert entry["icp_mm"] < 1.5 and entry["vertex_mm"] < 4.0 and entry["uncovered_fraction"] < 0.02, entry
    for name in ("registration.npz", "metrics.json", "heatmap.png", "registered.ply"):
        assert (out / BODY / name).is_file(), name
    metrics = json.loads((out / BODY / "metrics.json").read_text())
    assert metrics["metrics"]["outlier_fraction"] == entry["uncovered_fraction"]
    assert metrics["item"] == BODY and metrics["n_landmarks"] == 0

    # resumed: the registered body is skipped, and --limit 0 registers nothing more
    stamp = (out / BODY / "registration.npz").stat().st_mtime_ns
    assert main(command + ["--limit", "0"]) == 0
    assert "1/2 items registered" in capsys.readouterr().out
    assert (out / BODY / "registration.npz").stat().st_mtime_ns == stamp
    assert list(json.loads((out / "manifest.json").read_text())["items"]) == [BODY]


@pytest.mark.slow
def test_a_scan_that_is_not_a_person_is_refused(tmp_path, capsys):
    """A box of a body's height: with landmark detection on, refused before registering
    (MediaPipe sees no person in the renders); with ``--no-detect``, registered and then
    refused, 64 % of its points being over 5 cm from the template (measured)."""
    box = trimesh.creation.box(extents=(0.6, 1.7, 0.6))
    points, _ = trimesh.sample.sample_surface(box, 4000, seed=0)
    path = tmp_path / "box.ply"
    trimesh.PointCloud(points + [0.0, 0.85, 0.0]).export(path)
    out = tmp_path / "out"
    command = ["register", str(path), "--model", "ghuml", "--out", str(out)]
    with pytest.warns(UserWarning, match="no colours; detecting on uniformly grey"):
        assert main(command + ["--views", "2"]) == 1
    assert "found a person in 0 of 6 renders" in capsys.readouterr().err
    assert not (out / "box" / "registration.npz").exists()
    with pytest.warns(RegistrationWarning, match=r"6\d\.\d% of the body scan's points"):
        assert main(command + ["--no-detect"]) == 1
    assert "does not match the scan" in capsys.readouterr().err
    assert (out / "box" / "registration.npz").is_file()      # written before the check: nothing is lost
