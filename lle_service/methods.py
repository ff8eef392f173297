"""The methods an experiment can name (``method:`` in YAML).

This table is the schema's source of truth for which names are valid; the builder
(`lle_service.builder`) maps each name to its RLModule, learner and settings. A name is
listed here only once it is implemented end to end.
"""

from __future__ import annotations

METHODS: dict[str, str] = {
    "sac": "SAC on the shared backbone (reward encoder shared by actor and critics, "
    "trained by the critic loss; DESIGN.md §4).",
}


def known_methods() -> list[str]:
    return sorted(METHODS)
