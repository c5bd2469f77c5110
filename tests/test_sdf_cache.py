"""The on-disk cache of hand SDF grids gives back the SDF it stored, and never fails a command."""

from __future__ import annotations

import torch

from cgen_tool.hand.model import HandModel
from cgen_tool.hand.sdf import PiecewiseHandSDF
from cgen_tool.core.paths import cache_dir
from cgen_tool.hand.presets import load_pose
from cgen_tool.hand.sdf_cache import cached_hand_sdf


def test_cached_sdf_equals_a_fresh_one_and_is_reused(tmp_path, monkeypatch):
    monkeypatch.setenv("CGEN_TOOL_CACHE", str(tmp_path / "cache"))
    hand = HandModel.builtin("right")
    fresh = PiecewiseHandSDF(hand, resolution=12)
    first = cached_hand_sdf(hand, resolution=12)             # builds and stores
    files = list(cache_dir().glob("hand_sdf_*.npz"))
    assert len(files) == 1
    stamp = files[0].stat().st_mtime_ns
    second = cached_hand_sdf(hand, resolution=12)            # reads back
    assert files[0].stat().st_mtime_ns == stamp
    posed = hand.skin(load_pose("fist", hand))
    points = posed.vertices[:, ::7] + 0.004 * torch.randn(1, len(posed.vertices[0, ::7]), 3, generator=torch.Generator().manual_seed(0))
    expected = fresh.part_distances(points, posed)
    for sdf in (first, second):
        torch.testing.assert_close(sdf.part_distances(points, posed), expected)
        torch.testing.assert_close(sdf.part_distances(points, posed, cutoff=0.02), fresh.part_distances(points, posed, cutoff=0.02))
    other = cached_hand_sdf(hand, hand.default_shape() + 0.2, resolution=12)   # another shape: another entry
    assert len(list(cache_dir().glob("hand_sdf_*.npz"))) == 2
    assert not torch.allclose(other.part_distances(points, posed), expected)


def test_a_corrupt_or_unwritable_cache_is_skipped(tmp_path, monkeypatch):
    monkeypatch.setenv("CGEN_TOOL_CACHE", str(tmp_path / "cache"))
    hand = HandModel.builtin("right")
    cached_hand_sdf(hand, resolution=12)
    (entry,) = cache_dir().glob("hand_sdf_*.npz")
    entry.write_bytes(b"not a zip file")
    posed = hand.skin(load_pose("relaxed", hand))
    rebuilt = cached_hand_sdf(hand, resolution=12)
    expected = PiecewiseHandSDF(hand, resolution=12)(posed.vertices, posed)
    torch.testing.assert_close(rebuilt(posed.vertices, posed), expected)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    monkeypatch.setenv("CGEN_TOOL_CACHE", str(blocker / "cache"))   # under a file: cannot be made
    torch.testing.assert_close(cached_hand_sdf(hand, resolution=12)(posed.vertices, posed), expected)
    # a folder that exists but may not be written (a shared or read-only cache; as root,
    # permission bits do not stop writes, so the permission check is what says no)
    monkeypatch.setenv("CGEN_TOOL_CACHE", str(tmp_path / "read_only"))
    (tmp_path / "read_only").mkdir()
    monkeypatch.setattr("cgen_tool.core.atomic.os.access", lambda *args, **kwargs: False)
    torch.testing.assert_close(cached_hand_sdf(hand, resolution=12)(posed.vertices, posed), expected)
    assert not list((tmp_path / "read_only").iterdir())
