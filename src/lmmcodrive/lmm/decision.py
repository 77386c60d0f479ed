"""One decision of the model as the paper's pipeline makes it (DESIGN §7–8): retrieve, decide, remember.

1. **Retrieve**: the episode's memory (``lmm.experience``) finds the past decisions of the same kind whose scenes
   are most like this one; they become few-shot turns of a *new* prompt (the caller's is left as it was), the least
   similar dropped first while the prompt is over ``lmm.prompt_budget`` tokens.
2. **Decide**: the session (``lmm.session``) asks the model: cache, repair turn, fallback, circuit breaker, log.
3. **Remember**: a usable decision is stored in the memory with the query's embedding; its record id goes into the
   decision's log line and into ``session.decisions`` (where reflection finds the decisions behind a collision).

Only scheduling and grouping decisions use the memory; a reflection (``lmm.reflection``) asks the session directly
and stores a lesson instead.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from lmmcodrive.lmm.session import LMMSession, Outcome, Prompt

#: The kinds of decision that retrieve from and are remembered in the memory.
REMEMBERED = ("schedule", "group")


def with_examples(prompt: Prompt, examples: list, budget: int) -> Prompt:
    """``prompt`` with the few-shot ``examples`` (most similar first), cut from the end until the prompt's
    estimated size is within ``budget`` tokens."""
    out = dataclasses.replace(prompt, examples=list(examples))
    while out.examples and out.estimated_tokens() > budget:
        out.examples = out.examples[:-1]  # the least similar example goes first
    return out


def decide(
    session: LMMSession,
    prompt: Prompt,
    time: float,
    decode: Callable[[str | None], Any],
    describe: Callable[[Any], Any] = lambda d: d,
) -> Outcome:
    """The decision for ``prompt`` at simulated ``time`` [s] (see the module docstring); ``decode`` and
    ``describe`` as for ``LMMSession.ask``."""
    experience = session.experience
    if experience is None or prompt.kind not in REMEMBERED or session.blocked(time):
        return session.ask(prompt, time, decode, describe)
    query = prompt
    asked = with_examples(query, experience.retrieve(query, time, session.episode), session.config.prompt_budget)

    def remember(text: str, decision) -> int | None:
        return experience.remember(query, text, decision, time, session.episode)

    return session.ask(asked, time, decode, describe, remember)
