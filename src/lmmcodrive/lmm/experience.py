"""Experience in the loop: retrieval of similar past decisions as few-shot turns, remembering new decisions, and
the outcomes that followed them (DESIGN §8, the paper's memory and retrieval modules).

Before each decision the session asks ``retrieve``: the query's first BEV frame is embedded, the ``top_k`` most
cosine-similar records of the same kind (and embedder) come back, and each becomes a few-shot pair before the
question: a user turn (the record's prompt and image, with the outcome that followed it and any lesson from a
reflection) and an assistant turn (its answer). An empty memory gives no turns. After a usable answer,
``remember`` stores the decision (origin ``lmm``, with the embedding computed for the query); at the end of the
episode ``finish_episode`` writes the outcomes: for a schedule, the pick-up wait of each request it assigned (None
if never picked up); for a grouping, the collisions and the smallest distance between vehicle centres at the end of
the rounds within ``memory.outcome_window`` seconds after it.

Record and replay: a recording run stores, in the answer cache, which records each question retrieved and those
records as they were, keyed by episode, time, kind and the question's images; a replay takes them from there
(read-only, no live memory needed) and writes nothing to the memory, so its prompts, and so its cache keys, are
those of the recording while the live memory grows. Recording the same experiment again (with a memory that has
grown since, so other examples and other answers) replaces the stored retrievals: a replay reproduces the last
recording.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

import numpy as np

from lmmcodrive.config import MemoryConfig
from lmmcodrive.lmm.cache import AnswerCache
from lmmcodrive.lmm.embed import Embedder, embedder_id
from lmmcodrive.lmm.memory import MemoryRecord, MemoryStore


@dataclass
class Example:
    """A retrieved record as a few-shot pair: the user turn's text and image, the assistant's answer."""

    record: dict
    image: bytes | None
    similarity: float

    def user_text(self) -> str:
        r = self.record
        head = (
            f"A past {r['kind']} decision from memory (record {r['id']}, {r['origin']}, similarity "
            f"{self.similarity:.2f})."
        )
        if r.get("outcome") is not None:
            head += f" What followed it: {_outcome_text(r['kind'], r['outcome'])}."
        if r.get("lesson"):
            head += f" Lesson learned from it: {r['lesson']}"
        return head + "\n\n" + r["prompt"]


def _outcome_text(kind: str, outcome: dict) -> str:
    if kind == "schedule":
        waits = outcome.get("waits", {})
        done = [w for w in waits.values() if w is not None]
        text = f"{len(done)} of {len(waits)} assigned passengers picked up"
        return text + (f", mean wait {np.mean(done):.0f} s" if done else "")
    gap = outcome.get("min_distance", float("nan"))
    return f"{outcome.get('collisions', 0)} collisions, smallest distance {gap:.1f} m"


@dataclass
class _Remembered:
    rid: int
    kind: str
    time: float
    decision: object


@dataclass
class Experience:
    """One run's memory use: the store (None when replaying), the embedder, the answer cache (for the retrieval
    snapshot), and whether the run replays."""

    config: MemoryConfig
    store: MemoryStore | None
    embedder: Embedder | None  # None when replaying (retrieval comes from the cache)
    cache: AnswerCache | None
    replay: bool
    run: str = ""
    remembered: list[_Remembered] = field(default_factory=list)
    _last: dict = field(default_factory=dict)

    @property
    def embedder_id(self) -> str:
        return embedder_id(self.config.retrieval, self.config.swin_model)

    def _query_key(self, prompt, time: float, episode: str) -> str:
        keys = [k for _, k in prompt.images]
        blob = json.dumps([episode, round(float(time), 3), prompt.kind, self.embedder_id, self.config.top_k, keys])
        return hashlib.sha256(blob.encode()).hexdigest()

    def retrieve(self, prompt, time: float = 0.0, episode: str = "") -> list[Example]:
        """The few-shot examples for ``prompt`` (which carries its scene and frames), asked at ``time`` in
        ``episode``; a replay gets those of the last recording of that decision."""
        if self.config.top_k <= 0 or prompt.scene is None or not prompt.frames:
            return []
        query = self._query_key(prompt, time, episode)
        if self.replay:
            found = self.cache.get_retrieval(query) if self.cache is not None else None
            return [Example(rec, image, rec.pop("similarity")) for rec, image in (found or [])]
        png = prompt.images[0][0] if prompt.images else None
        emb = self.embedder.embed(prompt.scene, prompt.frames[0], png)
        self._last[id(prompt)] = emb
        hits = self.store.top_k(emb, prompt.kind, self.embedder.id, self.config.top_k) if self.store else []
        examples = []
        for rid, sim in hits:
            rec = self.store.get(rid)
            if rec is not None:
                examples.append(
                    Example(rec.summary() | {"prompt": rec.prompt, "response": rec.response}, rec.image, sim)
                )
        if self.cache is not None:
            self.cache.put_retrieval(
                query, [({**e.record, "similarity": round(e.similarity, 6)}, e.image) for e in examples]
            )
        for e in examples:
            e.similarity = round(e.similarity, 6)
        return examples

    def remember(
        self, prompt, response: str, decision, time: float, episode: str, origin: str = "lmm", pinned: bool = False
    ) -> int | None:
        """Store a usable decision (not when replaying); its record id."""
        if self.replay or self.store is None:
            return None
        emb = self._last.pop(id(prompt), None)
        if emb is None and prompt.scene is not None and prompt.frames:
            png = prompt.images[0][0] if prompt.images else None
            emb = self.embedder.embed(prompt.scene, prompt.frames[0], png)
        record = MemoryRecord(
            kind=prompt.kind,
            origin=origin,
            pinned=pinned,
            prompt=prompt.user,
            response=response,
            decision=decision,
            image=prompt.images[0][0] if prompt.images else None,
            embedding=emb,
            embedder=self.embedder.id if emb is not None else None,
            run=self.run,
            episode=episode,
            time=time,
        )
        rid = self.store.add(record)
        self.remembered.append(_Remembered(rid, prompt.kind, time, decision))
        return rid

    def finish_episode(self, world, rounds: list[dict]) -> None:
        """Write the outcomes of this episode's remembered decisions."""
        if self.store is None:
            self.remembered.clear()
            return
        window = self.config.outcome_window
        for m in self.remembered:
            if m.kind == "schedule":
                waits = {}
                for r in m.decision:
                    rec = world.records.get(int(r))
                    picked = rec is not None and not np.isnan(rec.pickup_time)
                    waits[str(r)] = round(float(rec.pickup_time - rec.time), 3) if picked else None
                outcome = {"waits": waits}
            else:
                before = [r for r in rounds if r["time"] <= m.time + 1e-9]
                after = [r for r in rounds if m.time < r["time"] <= m.time + window + 1e-9]
                start = before[-1]["collisions"] if before else 0
                outcome = {
                    "collisions": int(after[-1]["collisions"] - start) if after else 0,
                    "min_distance": round(min((r["min_gap"] for r in after), default=float("nan")), 3),
                }
            self.store.set_outcome(m.rid, outcome)
        self.remembered.clear()
