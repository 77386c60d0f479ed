"""``lmmcodrive lmm check``: one small question to an endpoint before a whole comparison is spent on it.

It draws a 384 px scheduling BEV of the built-in town with three vehicles and asks how many vehicles the image
shows, and reports: whether the endpoint answered, the model the server names, whether it takes images (asked
again without the image when the image is refused) and JSON-schema output (the strictest answer format it
accepted), whether the answer was right, latency and tokens. Nothing is cached and no retries are made.
"""

from __future__ import annotations

import numpy as np

from lmmcodrive.config import LMMConfig
from lmmcodrive.errors import LMMError
from lmmcodrive.lmm.client import LMMClient, endpoint_host
from lmmcodrive.lmm.images import data_url, png_bytes
from lmmcodrive.lmm.parse import AnswerError, extract_json
from lmmcodrive.lmm.prompts import CHECK_SCHEMA, load_template
from lmmcodrive.lmm.runtime import resolve_base_url
from lmmcodrive.render.bev import BEVConfig, render_bev
from lmmcodrive.sim.snapshot import WorldSnapshot

VEHICLES = 3


def check_scene() -> WorldSnapshot:
    """Three vehicles on three long segments of the built-in town, no requests."""
    from lmmcodrive.maps import load_map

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
    client = _client(config)
    out = {"endpoint": endpoint_host(client.base_url), "model": config.model, "reachable": False}
    try:
        answer = client.complete(with_image, CHECK_SCHEMA, "check")
        out["images"] = "yes"
    except LMMError as exc:
        error = str(exc)
        client.close()
        client = _client(config)
        try:  # refused the image, or not reachable at all?
            answer = client.complete([{"role": "user", "content": question}], CHECK_SCHEMA, "check")
            out["images"] = f"no ({error})"
        except LMMError as exc2:
            out["error"] = str(exc2)
            return out
        finally:
            client.close()
    out.update(
        reachable=True,
        server_model=answer.server_model,
        json_output=client.format,
        json_schema="yes" if client.format == "json_schema" else f"no (uses {client.format})",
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
