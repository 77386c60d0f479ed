"""Retrieval benchmark: embedding time per BEV, insert rate, and top-K query time over 1k, 10k and 100k records.

- Embedding: the layout embedder on the scenes of a DF episode (and a Swin Transformer, when the swin extra is
  installed and ``--swin DIR`` names a local checkpoint; else skipped, saying why).
- Insert: records of the size the product writes (a 768 px BEV PNG, prompt text, a layout embedding), one
  transaction each, as ``MemoryStore.add`` does.
- Query: top-5 of the same kind over N records, from the store's in-memory matrix (what retrieval uses), against
  the baseline of reading every embedding from SQLite for the query (the store without the matrix).

Goals: layout embedding <= 10 ms per BEV; top-5 over 10k records <= 5 ms, over 100k <= 50 ms.

    python benchmarks/retrieval.py [--sizes 1000,10000,100000] [--swin DIR] [--out results.json]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import median, percentile, print_table, write_json
from lmmcodrive.config import load_config
from lmmcodrive.experiment.episode import run_episode
from lmmcodrive.experiment.setup import build_scenario
from lmmcodrive.lmm.embed import LayoutEmbedder, make_embedder
from lmmcodrive.lmm.images import choose_frame, png_bytes
from lmmcodrive.lmm.memory import MemoryRecord, MemoryStore
from lmmcodrive.plan.planner import make_planner
from lmmcodrive.render.bev import BEVConfig, BEVRenderer
from lmmcodrive.schedule import make_dispatcher


def scenes(n_rounds: int):
    config = load_config(None, {"render": {"record": False}, "episode": {"time_cap": float(n_rounds)}})
    sc = build_scenario(config)
    out = []
    run_episode(sc, config, make_dispatcher("df"), make_planner(config.planner, config.vehicle), 1,
                lambda w: out.append(w.snapshot()))  # fmt: skip
    return out


def time_embedder(embedder, snaps, renderer) -> tuple[list[float], int]:
    times, dim = [], 0
    for s in snaps:
        frame = choose_frame(s, 25.0, 120.0)
        png = png_bytes(renderer.render(s, BEVConfig(width=768, height=768))[0])
        t = time.perf_counter()
        v = embedder.embed(s, frame, png)
        times.append(time.perf_counter() - t)
        dim = len(v)
    return times, dim


def baseline_top_k(store: MemoryStore, q: np.ndarray, k: int) -> list[int]:
    """Top-k read straight from SQLite every query (no in-memory matrix)."""
    rows = store._db.execute(
        "SELECT id, embedding FROM records WHERE kind = 'schedule' AND embedder = 'bench'"
    ).fetchall()
    ids = np.array([r[0] for r in rows])
    m = np.frombuffer(b"".join(r[1] for r in rows), dtype="<f4").reshape(len(rows), -1)
    sim = (m @ q) / np.maximum(np.linalg.norm(m, axis=1), 1e-12)
    return ids[np.argsort(-sim)[:k]].tolist()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,10000,100000", help="store sizes (default 1000,10000,100000)")
    ap.add_argument("--rounds", type=int, default=30, help="scenes to embed (default 30)")
    ap.add_argument("--queries", type=int, default=20, help="queries per size (default 20)")
    ap.add_argument("--swin", metavar="DIR", help="a local Swin checkpoint to time as well")
    ap.add_argument("--out", help="JSON output path (default benchmarks/results/retrieval.json)")
    args = ap.parse_args()
    sizes = [int(x) for x in args.sizes.split(",")]
    renderer = BEVRenderer()
    snaps = scenes(args.rounds)
    result: dict = {"embedders": {}, "sizes": {}}
    rows = []
    embedders = [("layout", LayoutEmbedder())]
    if args.swin:
        embedders.append(("swin", make_embedder("swin", args.swin)))
    else:
        print("skip swin: no --swin DIR (a local checkpoint; needs pip install 'lmmcodrive[swin]')")
    for name, emb in embedders:
        times, dim = time_embedder(emb, snaps, renderer)
        rows.append([name, dim, f"{median(times) * 1e3:.2f}", f"{percentile(times, 90) * 1e3:.2f}"])
        result["embedders"][name] = {"dim": dim, "ms_median": median(times) * 1e3}
    print_table("Embedding time per BEV [ms]", ["embedder", "dim", "median", "p90"], rows)

    dim = result["embedders"]["layout"]["dim"]
    png = png_bytes(renderer.render(snaps[-1], BEVConfig(width=768, height=768))[0])
    rng = np.random.default_rng(0)
    qrows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            store = MemoryStore(Path(tmp) / f"m{n}.sqlite", capacity=n + 100)
            # timed inserts of product-size records, then the rest in bulk (embeddings only)
            timed = min(200, n)
            t = time.perf_counter()
            for _ in range(timed):
                store.add(MemoryRecord("schedule", "lmm", prompt="x" * 3000, image=png,
                                       embedding=rng.random(dim, dtype=np.float32), embedder="bench"))  # fmt: skip
            insert_s = (time.perf_counter() - t) / timed
            batch = 5000
            for start in range(timed, n, batch):
                store.add_many([MemoryRecord("schedule", "lmm", embedding=rng.random(dim, dtype=np.float32),
                                             embedder="bench") for _ in range(min(batch, n - start))])  # fmt: skip
            t = time.perf_counter()
            store.matrix("schedule", "bench")
            build_s = time.perf_counter() - t
            qs = rng.random((args.queries, dim), dtype=np.float32)
            fast, slow = [], []
            for q in qs:
                t = time.perf_counter()
                top = [i for i, _ in store.top_k(q, "schedule", "bench", 5)]
                fast.append(time.perf_counter() - t)
            for q in qs[: max(3, args.queries // 5)]:
                t = time.perf_counter()
                base = baseline_top_k(store, q, 5)
                slow.append(time.perf_counter() - t)
            assert top[0] == baseline_top_k(store, qs[-1], 5)[0]
            qrows.append([n, f"{insert_s * 1e3:.2f}", f"{1 / insert_s:.0f}", f"{build_s * 1e3:.0f}",
                          f"{median(fast) * 1e3:.2f}", f"{median(slow) * 1e3:.1f}",
                          f"{median(slow) / median(fast):.0f}x"])  # fmt: skip
            result["sizes"][str(n)] = {
                "insert_ms": insert_s * 1e3,
                "matrix_build_ms": build_s * 1e3,
                "top5_ms_matrix": median(fast) * 1e3,
                "top5_ms_sqlite": median(slow) * 1e3,
            }
            del base
            store.close()
    print_table(
        f"Memory store: insert and top-5 query ({dim}-dim layout embeddings)",
        [
            "records",
            "insert ms",
            "inserts/s",
            "matrix build ms",
            "top-5 ms (matrix)",
            "top-5 ms (SQLite scan)",
            "speed-up",
        ],
        qrows,
    )
    write_json("retrieval", result, args.out)


if __name__ == "__main__":
    main()
