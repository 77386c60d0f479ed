"""``lmmcodrive lmm check``: one small question to an endpoint before a whole comparison is spent on it.

It draws a 384 px scheduling BEV of the built-in town with three vehicles and asks how many vehicles the image
shows, and reports: whether the endpoint answered, the model the server names, whether it takes images (asked
again without the image when the image is refused; when it is accepted, asked again without it to compare the
prompt tokens, since a server may accept an image and drop it) and JSON-schema output (the strictest answer format it
accepted, and each format it refused with the server's reason), whether the answer was right, latency and tokens.
Nothing is cached and no retries are made. The URL is checked before any call; OpenAI's endpoint without a key is
reported as such, and an endpoint that cannot be reached says how (refused, no HTTP, no such host, TLS).
"""

from __future__ import annotations

import os

import numpy as np

from lmmcodrive.config import LMMConfig
from lmmcodrive.errors import LMMError
from lmmcodrive.lmm.client import OPENAI_URL, LMMClient, check_base_url, endpoint_host
from lmmcodrive.lmm.images import data_url, png_bytes
from lmmcodrive.lmm.parse import AnswerError, extract_json
from lmmcodrive.lmm.prompts import CHECK_SCHEMA, load_template
from lmmcodrive.lmm.runtime import resolve_base_url
from lmmcodrive.maps import load_map
from lmmcodrive.render.bev import BEVConfig, render_bev
from lmmcodrive.snapshot import WorldSnapshot

VEHICLES = 3
# every vision encoder spends more prompt tokens than this on a 384 px image (OpenAI's low detail 85, LLaVA's 576,
# Qwen2-VL's about 200): a prompt with the image that counts fewer more than the same prompt without it was not seen
IMAGE_TOKENS_MIN = 32


def check_scene() -> WorldSnapshot:
    """Three vehicles on three long segments of the built-in town, no requests."""

    net = load_map("gridtown")
    segs = sorted((s for s in net.segments if not s.is_junction), key=lambda s: -s.length)[:VEHICLES]
    x = np.array([[*s.xy[len(s.xy) // 2], s.yaw[len(s.xy) // 2], 5.0] for s in segs])
    n = len(x)
    return WorldSnapshot(
        network=net,
        time=0.0,
        vehicle_ids=np.arange(n),
        x=x,
        status=np.zeros(n, dtype=int),
        target_xy=np.full((n, 2), np.nan),
        destination_xy=np.full((n, 2), np.nan),
        lanes=np.array([tuple(s.lane_id) for s in segs]),
        request_ids=np.zeros(0, dtype=int),
        request_xy=np.zeros((0, 2)),
        request_wait=np.zeros(0),
    )


def _client(config: LMMConfig) -> LMMClient:
    return LMMClient(
        resolve_base_url(config),
        config.model,
        temperature=config.temperature,
        max_completion_tokens=64,
        timeout=config.timeout,
        retries=0,
        response_format=config.response_format,
        fresh=True,
    )


def check_endpoint(config: LMMConfig) -> dict:
    """What ``lmm check`` prints, as a dict."""
    question = load_template("check").render()
    png = png_bytes(render_bev(check_scene(), BEVConfig(width=384, height=384, font_size=13)))
    with_image = [
        {
            "role": "user",
            "content": [
                {"type": "text", "text": question},
                {"type": "image_url", "image_url": {"url": data_url(png), "detail": config.detail}},
            ],
        }
    ]
    base_url = resolve_base_url(config)
    check_base_url(base_url, "--lmm-base-url" if config.base_url else "$OPENAI_BASE_URL")
    out = {"endpoint": endpoint_host(base_url), "model": config.model, "reachable": False}
    if (base_url is None or base_url.rstrip("/") == OPENAI_URL) and not os.environ.get("OPENAI_API_KEY"):
        out["error"] = (
            "no API key: OpenAI's endpoint needs OPENAI_API_KEY; a local server is named with --lmm-base-url URL"
        )
        return out
    client = _client(config)
    refused: dict[str, str] = {}
    try:
        answer = client.complete(with_image, CHECK_SCHEMA, "check")
        out["images"] = "yes"
    except LMMError as exc:
        error = str(exc)
        refused.update(client.refused)
        client.close()
        client = _client(config)
        try:  # refused the image, or not reachable at all?
            answer = client.complete([{"role": "user", "content": question}], CHECK_SCHEMA, "check")
            out["images"] = f"no ({error})"
        except LMMError as exc2:
            refused.update(client.refused)
            if refused:  # it answered: it refused formats, then failed for another reason
                out["reachable"] = True
                out["formats_refused"] = _refusals(refused)
            out["error"] = str(exc2)
            return out
        finally:
            client.close()
    if out["images"] == "yes" and answer.prompt_tokens is not None:
        # a server that accepts the image may still drop it (a text-only model behind a chat template that skips
        # image parts): ask once more without it and compare what the prompts counted
        try:
            plain = client.complete([{"role": "user", "content": question}], CHECK_SCHEMA, "check")
        except LMMError as exc:
            out["images_probe"] = f"the question without the image failed: {exc}"
        else:
            if plain.prompt_tokens is not None and answer.prompt_tokens < plain.prompt_tokens + IMAGE_TOKENS_MIN:
                out["images"] = (
                    f"accepted, not seen (the prompt counted {answer.prompt_tokens} tokens with the image and "
                    f"{plain.prompt_tokens} without: the server drops it; a vision model, with llama.cpp its "
                    "--mmproj projector, sees it)"
                )
    refused.update(client.refused)
    out.update(
        reachable=True,
        server_model=answer.server_model,
        json_output=client.format,
        json_schema="yes" if client.format == "json_schema" else f"no (uses {client.format})",
        formats_accepted=client.format,
        formats_refused=_refusals(refused) if refused else "none",
        latency_s=round(answer.latency, 3),
        prompt_tokens=answer.prompt_tokens,
        completion_tokens=answer.completion_tokens,
        answer=(answer.text or "")[:200],
    )
    try:
        counted = extract_json(answer.text).get("vehicles")
        out["answer_correct"] = counted == VEHICLES if out["images"] == "yes" else None
    except AnswerError as exc:
        out["answer_correct"] = False
        out["answer_error"] = str(exc)
    client.close()
    return out


def _refusals(refused: dict[str, str]) -> str:
    return "; ".join(f"{fmt}: {reason}" for fmt, reason in refused.items())
