"""Publishing a final front on the bus, for whoever analyses it (the analysis service).

The run (as it ends) and ``crystalbox replay --publish`` push a
:class:`~crystalbox.io.protocol.FrontPublication` to ``crystalbox/front`` as a query
payload; every receiver serving that key (``analysis.service.serve_fronts``)
answers with a :class:`~crystalbox.io.protocol.FrontReceipt`, so the publisher learns who
took it. A query, not a put: the bus has no publish/subscribe, and a receipt tells the
publisher that nobody was listening instead of leaving it to guess.
"""

from __future__ import annotations

import logging

from crystalbox.errors import ProtocolError
from crystalbox.io.bus import Bus
from crystalbox.io.keys import front_key
from crystalbox.io.protocol import FrontPublication, FrontReceipt

logger = logging.getLogger(__name__)


def publish_front(bus: Bus, publication: FrontPublication, *, namespace: str = "",
                  timeout: float = 5.0) -> tuple[FrontReceipt, ...]:
    """Push a final front to every receiver serving ``crystalbox/front``; their receipts.

    Waits until every receiver has answered or ``timeout`` seconds pass; with nobody
    serving the key it returns at once with no receipt (logged). Invalid answers are
    logged and dropped.
    """
    replies = bus.fetch(front_key(namespace), payload=publication.to_bytes(), timeout=timeout)
    receipts = []
    for payload in replies:
        try:
            receipt = FrontReceipt.from_bytes(payload)
        except ProtocolError as error:
            logger.warning("ignoring an invalid front receipt: %s", error)
            continue
        if receipt.run_id != publication.run_id:
            logger.warning("ignoring a receipt from %s for run %s", receipt.receiver, receipt.run_id)
            continue
        receipts.append(receipt)
    if receipts:
        logger.info("front of run %s (%d laws) taken by %s", publication.run_id, len(publication.laws),
                    ", ".join(sorted(r.receiver for r in receipts)))
    else:
        logger.info("front of run %s published on %s; no receiver answered", publication.run_id,
                    front_key(namespace))
    return tuple(receipts)
