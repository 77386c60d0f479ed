"""LMM overhead benchmark: what the project spends around the model, per decision and per episode.

1. Per decision (scheduling and graph evolution), with the local scripted server (tests/lmm/server.py) answering
   at once: the scene snapshot, framing, BEV, PNG encoding, text, request building, hashing (the cache key), the
   cache lookup, the HTTP round trip (SDK and local server, no model), parsing and validation, the log line.
   Measured on the scenes of a DF episode's dispatch periods and MPC rounds. Goal: <= 100 ms per decision
   besides the round trip.
2. Per episode: the wall time of a replayed LMM episode against the same episode with DF, scheduling only
   (``--methods lmm``, Manhattan grouping; goal <= 1.5x) and with LMM grouping every round (ratio reported).

    python benchmarks/lmm_overhead.py [--map gridtown] [--time-cap 120] [--out results.json]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from _common import REPO, median, percentile, print_table, write_json

sys.path.insert(0, str(REPO))  # the scripted server of the tests

from tests.lmm.server import ScriptedServer, reading_model

from lmmcodrive.config import apply_overrides, load_config
from lmmcodrive.experiment.episode import run_episode
from lmmcodrive.experiment.setup import build_scenario
from lmmcodrive.lmm.cache import AnswerCache, cache_key
from lmmcodrive.lmm.client import LMMClient
from lmmcodrive.lmm.grouping import decode_groups
from lmmcodrive.lmm.images import choose_frames, frame_text, image_key, png_bytes, render_frame
from lmmcodrive.lmm.prompts import GROUP_SCHEMA, SCHEDULE_SCHEMA, load_template
from lmmcodrive.lmm.runtime import open_runtime
from lmmcodrive.lmm.session import LMMSession, Prompt, RunBudget
from lmmcodrive.plan.planner import make_planner
from lmmcodrive.render.bev import BEVRenderer
from lmmcodrive.render.text import decision_message, grouping_message, system_message
from lmmcodrive.schedule import make_dispatcher
from lmmcodrive.schedule.lmm import decode_assignment

STEPS = ("scene", "frame", "bev", "png", "text", "request", "hash", "cache", "round trip", "parse", "log")


def collect_scenes(config, scenario, every_round: bool):
    """The decision scenes of a DF episode: at each dispatch period with free vehicles and pending requests
    (scheduling), or every MPC round (graph evolution), with the seconds the scene snapshot took."""
    scenes = []

    def grab(world):
        t0 = time.perf_counter()
        if every_round:
            g = world.grouping_snapshot()
            scene = g.scene()
            scenes.append(("group", g, None, scene, time.perf_counter() - t0))
        elif abs(world.time % config.schedule.period) < 1e-6:
            d = world.dispatch_snapshot()
            t0 = time.perf_counter()
            scene = world.snapshot(free_distance=d.distance)
            if len(d.vehicle_ids) and len(d.request_ids):
                scenes.append(("schedule", None, d, scene, time.perf_counter() - t0))

    planner = make_planner(config.planner, config.vehicle)
    run_episode(scenario, config, make_dispatcher("df"), planner, 1, grab)
    return scenes


def time_decisions(config, scenes, server, cache_path) -> list[dict]:
    c = config.lmm
    renderer = BEVRenderer()
    client = LMMClient(server.url, "scripted", retries=0)
    session = LMMSession(c, client, AnswerCache(cache_path), RunBudget(10**6, 10**12), "bench", None)
    rows = []
    for kind, g, d, scene, scene_s in scenes:
        variant = "schedule" if kind == "schedule" else "graph"
        t = {"scene": scene_s}
        t0 = time.perf_counter()
        frames = choose_frames(scene, c.frame_margin, c.frame_min, variant, c.image_size / c.min_scale, c.max_images)
        t["frame"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        images = [render_frame(renderer, scene, f, c.image_size, variant) for f in frames]
        t["bev"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        pngs = [png_bytes(im) for im in images]
        t["png"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        keys = [image_key(scene, f, c.image_size, variant) for f in frames]
        template = load_template("schedule" if kind == "schedule" else "group")
        if kind == "schedule":
            body = decision_message(scene)
            user = template.render(frame=frame_text(frames, scene), decision=body, period="10")
        else:
            body = grouping_message(scene, 1.5)
            user = template.render(frame=frame_text(frames, scene, "graph"), decision=body, horizon="1.5")
        system = system_message(scene.network, variant)
        t["text"] = time.perf_counter() - t0
        prompt = Prompt(
            kind,
            template,
            system,
            user,
            SCHEDULE_SCHEMA if kind == "schedule" else GROUP_SCHEMA,
            list(zip(pngs, keys, strict=True)),
            c.detail,
        )
        t0 = time.perf_counter()
        messages = prompt.messages()
        t["request"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        key = cache_key("scripted", client.parameters, template.label, prompt.messages(keyed=True))
        t["hash"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        session.cache.get(key)
        t["cache"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        answer = client.complete(messages, prompt.schema)
        t["round trip"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if kind == "schedule":
            decode_assignment(answer.text, d)
        else:
            decode_groups(answer.text, g.vehicle_ids)
        t["parse"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        session.cache.put(key, "scripted", kind, answer.__dict__)
        t["log"] = time.perf_counter() - t0
        rows.append({"kind": kind, "images": len(frames), **t})
    client.close()
    return rows


def episode_wall(config, scenario, method, runtime=None, tmp=None) -> float:
    planner = make_planner(config.planner, config.vehicle)
    session = runtime.session("bench", None) if runtime is not None else None
    t = time.perf_counter()
    run_episode(scenario, config, make_dispatcher(method, session=session, config=config), planner, 1, lmm=session)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", default="gridtown")
    ap.add_argument("--time-cap", type=float, default=120.0, help="episode length [simulated s] (default 120)")
    ap.add_argument("--out", help="JSON output path (default benchmarks/results/lmm_overhead.json)")
    args = ap.parse_args()
    base = load_config(
        None, {"map": {"name": args.map}, "render": {"record": False}, "episode": {"time_cap": args.time_cap}}
    )
    scenario = build_scenario(base)
    tmp = Path(tempfile.mkdtemp(prefix="lmm-bench-"))
    result: dict = {"map": args.map, "time_cap": args.time_cap}
    with ScriptedServer(reading_model) as server:
        # 1. per decision
        rows = []
        for every_round in (False, True):
            scenes = collect_scenes(base, scenario, every_round)
            rows += time_decisions(base, scenes, server, tmp / "steps.sqlite")
        table = []
        for kind in ("schedule", "group"):
            sel = [r for r in rows if r["kind"] == kind]
            around = [sum(r[s] for s in STEPS if s != "round trip") * 1e3 for r in sel]
            table.append(
                [
                    kind,
                    len(sel),
                    *(f"{median([r[s] for r in sel]) * 1e3:.2f}" for s in STEPS),
                    f"{median(around):.1f}",
                    f"{percentile(around, 90):.1f}",
                ]
            )
            result[f"{kind}_ms"] = {s: median([r[s] for r in sel]) * 1e3 for s in STEPS}
            result[f"{kind}_around_ms_median"] = median(around)
            result[f"{kind}_around_ms_p90"] = percentile(around, 90)
        print_table(
            f"LMM overhead per decision on {args.map} [ms, median] (local server answering at once)",
            ["decision", "n", *STEPS, "around the model", "p90"],
            table,
        )

        # 2. per episode: record once, then replay against DF
        erows = []
        for grouping in ("manhattan", "lmm"):
            cfg = apply_overrides(
                base,
                {
                    "planner": {"grouping": grouping},
                    "lmm": {"base_url": server.url, "cache": str(tmp / f"{grouping}.sqlite")},
                },
            )
            rec = open_runtime(cfg.lmm)
            recorded = episode_wall(cfg, scenario, "lmm", rec)
            rec.close()
            rep = open_runtime(apply_overrides(cfg, {"lmm": {"cache_mode": "replay"}}).lmm)
            asked = len(server.requests)
            replayed = episode_wall(cfg, scenario, "lmm", rep)
            rep.close()
            assert len(server.requests) == asked, "replay touched the network"
            df_cfg = cfg if grouping == "manhattan" else apply_overrides(cfg, {"planner": {"grouping": "manhattan"}})
            df = episode_wall(df_cfg, scenario, "df")
            erows.append(
                [
                    f"lmm, grouping {grouping}",
                    f"{df:.1f}",
                    f"{recorded:.1f}",
                    f"{replayed:.1f}",
                    f"{replayed / df:.2f}x",
                ]
            )
            result[f"episode_{grouping}"] = {
                "df_s": df,
                "recorded_s": recorded,
                "replayed_s": replayed,
                "replay_over_df": replayed / df,
            }
        print_table(
            f"Episode wall time on {args.map}, {args.time_cap:g} s simulated [s]",
            ["LMM episode", "DF (Manhattan)", "recorded", "replayed", "replayed / DF"],
            erows,
        )
    write_json("lmm_overhead", result, args.out)


if __name__ == "__main__":
    main()
