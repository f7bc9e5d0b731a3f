"""Which training seeds of a learned agent to score: shared by ``kalpose compare`` (:mod:`train.report`)
and the AP table (:mod:`train.ap_table`)."""

from __future__ import annotations

import logging
from collections.abc import Sequence

logger = logging.getLogger(__name__)


def pick_train_seeds(name: str, requested: Sequence[int], available: Sequence[int]) -> list[int]:
    """The training seeds of ``requested`` that agent ``name`` has (``available``), in order.

    None of them: an error naming both (``--train-seeds 7`` used to score seed 0 silently); some
    missing: one log line naming the ones left out.

    Raises:
        ValueError: no requested seed is available.
    """
    chosen = [s for s in requested if s in available]
    if not chosen:
        raise ValueError(
            f"{name}: no training seed of --train-seeds {','.join(map(str, requested))} is shipped "
            f"(it has {','.join(map(str, available))}); pass those, or --weights RUN for a run of your own"
        )
    missing = [s for s in requested if s not in available]
    if missing:
        logger.info(
            "%s: training seed(s) %s not shipped; scoring %s",
            name,
            ",".join(map(str, missing)),
            ",".join(map(str, chosen)),
        )
    return chosen
