"""Where the shipped assets are found."""

from pathlib import Path

import pytest

from sim import assets


def test_checkout_assets_are_complete():
    root = assets.asset_root()
    for sub in ("objects", "hulls", "protocols", "kb"):
        assert (root / sub).is_dir()
    assert (root / "protocols" / "default.json").is_file()
    assert (root / "kb" / "default.json").is_file()


def test_environment_variable_wins_when_the_tree_is_complete(tmp_path, monkeypatch):
    for sub in ("objects", "hulls", "protocols", "kb"):
        (tmp_path / sub).mkdir()
    monkeypatch.setenv("GEONGRASP_ASSETS", str(tmp_path))
    assert assets.asset_root() == tmp_path


@pytest.mark.parametrize("missing", ["objects", "kb"])
def test_an_incomplete_tree_is_passed_over(tmp_path, monkeypatch, missing):
    for sub in ("objects", "hulls", "protocols", "kb"):
        if sub != missing:
            (tmp_path / sub).mkdir()
    monkeypatch.setenv("GEONGRASP_ASSETS", str(tmp_path))
    assert assets.asset_root() == Path(assets.__file__).resolve().parents[1] / "assets"
