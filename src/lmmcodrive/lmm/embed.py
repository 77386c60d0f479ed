"""Embedders of decision scenes for retrieval (DESIGN §8), behind one protocol and a registry.

- ``layout`` (the default, no weights): the BEV's semantic layers rasterised coarsely from the snapshot on a
  12 x 12 grid over the decision's first frame: lanes, vehicles by state (free, assigned, occupied), their headings
  (cosine and sine), pending requests, and pick-up targets and destinations; 8 x 144 = 1152 numbers. Scenes with
  similar traffic around similar roads rank close, wherever the frame lies on the map.
- ``swin``: a Swin Transformer (the paper: ImageNet-21k pre-training) through ``transformers``, average pooling of
  the last hidden states of the first BEV image. It is loaded from a local directory or the local Hugging Face cache
  only (``local_files_only``); nothing is ever downloaded. Needs the ``swin`` extra (torch, transformers).

An embedder has an ``id`` (records embedded by another id are never compared) and ``embed(scene, frame, png)``.
"""

from __future__ import annotations

import io
from typing import Protocol

import numpy as np

from lmmcodrive.errors import ConfigError, unknown
from lmmcodrive.lmm.images import Frame
from lmmcodrive.snapshot import WorldSnapshot

GRID = 12


class Embedder(Protocol):
    id: str

    def embed(self, scene: WorldSnapshot, frame: Frame, png: bytes | None) -> np.ndarray: ...


class LayoutEmbedder:
    """Coarse semantic layers of the scene in the frame (see the module docstring)."""

    id = f"layout-v1-{GRID}"

    def __init__(self) -> None:
        self._lanes: dict[int, np.ndarray] = {}

    def _lane_points(self, scene: WorldSnapshot) -> np.ndarray:
        key = id(scene.network)
        if key not in self._lanes:
            self._lanes[key] = np.concatenate([s.xy for s in scene.network.segments])
        return self._lanes[key]

    def embed(self, scene: WorldSnapshot, frame: Frame, png: bytes | None = None) -> np.ndarray:
        cx, cy = frame.center
        h = frame.side / 2
        edges = (np.linspace(cx - h, cx + h, GRID + 1), np.linspace(cy - h, cy + h, GRID + 1))

        def hist(xy, weights=None) -> np.ndarray:
            xy = np.asarray(xy, dtype=float).reshape(-1, 2)
            keep = np.isfinite(xy).all(axis=1)
            if not keep.any():
                return np.zeros((GRID, GRID))
            w = None if weights is None else np.asarray(weights, dtype=float)[keep]
            return np.histogram2d(xy[keep, 0], xy[keep, 1], bins=edges, weights=w)[0]

        c = scene.centres
        yaw = scene.x[:, 2]
        layers = [
            0.3 * np.minimum(hist(self._lane_points(scene)) / 10.0, 1.0),
            *(hist(c[scene.status == s]) for s in range(3)),
            hist(c, np.cos(yaw)),
            hist(c, np.sin(yaw)),
            hist(scene.request_xy),
            hist(np.concatenate([scene.target_xy, scene.destination_xy])),
        ]
        return np.stack(layers).astype(np.float32).ravel()


class SwinEmbedder:
    """Average-pooled last hidden states of a Swin Transformer, loaded locally (``transformers``)."""

    def __init__(self, model: str | None) -> None:
        try:
            import torch
            from transformers import AutoImageProcessor, AutoModel
        except ImportError:
            raise ConfigError(
                "--retrieval swin needs torch and transformers: pip install 'lmmcodrive[swin]' (a CPU-only torch "
                "keeps it small)"
            ) from None
        if not model:
            raise ConfigError(
                "--retrieval swin needs a model: memory.swin_model, a directory written by save_pretrained or a "
                "model id in the local Hugging Face cache (e.g. microsoft/swin-base-patch4-window7-224-in22k); "
                "nothing is downloaded"
            )
        try:
            self.processor = AutoImageProcessor.from_pretrained(model, local_files_only=True)
            self.model = AutoModel.from_pretrained(model, local_files_only=True).eval()
        except OSError as exc:
            raise ConfigError(
                f"memory.swin_model {model!r}: not found locally ({str(exc).splitlines()[0][:160]}); put a Swin "
                "checkpoint there (save_pretrained) or into the Hugging Face cache; nothing is downloaded"
            ) from None
        self._torch = torch
        self.id = f"swin:{model}"

    def embed(self, scene: WorldSnapshot, frame: Frame, png: bytes | None) -> np.ndarray:
        from PIL import Image

        if png is None:
            raise ValueError("the swin embedder needs the BEV image")
        image = Image.open(io.BytesIO(png)).convert("RGB")
        inputs = self.processor(images=image, return_tensors="pt")
        with self._torch.no_grad():
            hidden = self.model(**inputs).last_hidden_state  # (1, tokens, channels)
        return hidden.mean(dim=1)[0].float().numpy().astype(np.float32)


def embedder_id(name: str, swin_model: str | None = None) -> str:
    """The id records get from the embedder ``name`` (known without loading it, e.g. when replaying)."""
    return LayoutEmbedder.id if name == "layout" else f"swin:{swin_model}"


#: name -> factory(swin_model).
EMBEDDERS = {"layout": lambda swin_model: LayoutEmbedder(), "swin": SwinEmbedder}


def make_embedder(name: str, swin_model: str | None = None) -> Embedder | None:
    """The embedder called ``name`` (``layout``, ``swin``), or None for ``off``."""
    if name == "off":
        return None
    try:
        factory = EMBEDDERS[name]
    except KeyError:
        raise unknown("memory.retrieval", "embedder", name, [*EMBEDDERS, "off"]) from None
    return factory(swin_model)
