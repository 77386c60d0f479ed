"""Embedders of decision scenes: the weight-free layout embedding ranks similar scenes close; a tiny randomly
initialised Swin, saved with save_pretrained, loads through the real loading code and finds an image itself."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lmmcodrive.errors import ConfigError
from lmmcodrive.lmm.embed import LayoutEmbedder, SwinEmbedder, make_embedder
from lmmcodrive.lmm.images import choose_frame, png_bytes
from lmmcodrive.lmm.memory import MemoryRecord, MemoryStore
from lmmcodrive.render.bev import BEVConfig, render_bev
from tests.support import released_world, small_config


@pytest.fixture(scope="module")
def scene():
    return released_world(small_config(fleet={"vehicles": 6}, demand={"initial_requests": 6}), 5).snapshot()


def _moved(scene, dx):
    x = scene.x.copy()
    x[:, 0] += dx
    return dataclasses.replace(scene, x=x)


def test_layout_ranks_a_slightly_moved_scene_above_a_different_one(scene):
    emb = LayoutEmbedder()
    frame = choose_frame(scene, 25.0, 120.0)
    base = emb.embed(scene, frame)
    near = emb.embed(_moved(scene, 1.0), frame)
    other = dataclasses.replace(scene, x=scene.x[::-1].copy(), status=np.array([2, 2, 1, 1, 2, 2]))
    far = emb.embed(_moved(other, 60.0), frame)

    def cos(a, b):
        return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))

    assert base.shape == (1152,) and base.dtype == np.float32
    assert cos(base, near) > cos(base, far)
    assert cos(base, base) == pytest.approx(1.0)


def test_unknown_or_missing_embedders_are_one_line_errors():
    with pytest.raises(ConfigError, match="unknown embedder"):
        make_embedder("clip")
    assert make_embedder("off") is None


def test_a_tiny_swin_loads_from_a_local_directory_and_finds_an_image_itself(tmp_path, scene):
    pytest.importorskip("torch", reason="the swin extra (torch, transformers) is not installed")
    transformers = pytest.importorskip("transformers", reason="the swin extra (torch, transformers) is not installed")
    import torch

    torch.manual_seed(0)
    config = transformers.SwinConfig(
        image_size=32, patch_size=4, embed_dim=8, depths=[1, 1], num_heads=[2, 2], window_size=4
    )
    transformers.SwinModel(config).save_pretrained(tmp_path / "swin")
    transformers.ViTImageProcessor(size={"height": 32, "width": 32}).save_pretrained(tmp_path / "swin")
    emb = make_embedder("swin", str(tmp_path / "swin"))
    assert isinstance(emb, SwinEmbedder) and emb.id == f"swin:{tmp_path / 'swin'}"
    frame = choose_frame(scene, 25.0, 120.0)
    store = MemoryStore(tmp_path / "m.sqlite")
    pngs, ids = [], []
    for k, dx in enumerate((0.0, 40.0, -40.0, 80.0)):
        s = _moved(scene, dx)
        png = png_bytes(render_bev(s, BEVConfig(width=128, height=128)))
        vec = emb.embed(s, frame, png)
        assert vec.shape == (16,)  # the last stage's width: embed_dim * 2
        pngs.append(png)
        ids.append(store.add(MemoryRecord("schedule", "lmm", prompt=str(k), embedding=vec, embedder=emb.id)))
    for k, png in enumerate(pngs):
        hit = store.top_k(emb.embed(scene, frame, png), "schedule", emb.id, 1)
        assert hit[0][0] == ids[k] and hit[0][1] == pytest.approx(1.0, abs=1e-5)


def test_a_missing_swin_model_is_one_line_naming_what_to_do(tmp_path):
    pytest.importorskip("transformers", reason="the swin extra (torch, transformers) is not installed")
    with pytest.raises(ConfigError, match="not found locally") as err:
        make_embedder("swin", str(tmp_path / "nothing-here"))
    assert "\n" not in str(err.value) and "nothing is downloaded" in str(err.value)
    with pytest.raises(ConfigError, match="needs a model"):
        make_embedder("swin", None)
