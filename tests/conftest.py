"""Shared fixtures: one compiled scene per test module (compiling and building renderers takes ~1 s)."""

from __future__ import annotations

import pytest

from hgdagger.scene import FoldingScene, SceneConfig


@pytest.fixture(scope="module")
def scene():
    s = FoldingScene(SceneConfig())
    yield s
    s.close()
