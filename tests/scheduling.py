"""Whether the host grants this process a real-time scheduling policy, asked without keeping it."""

from __future__ import annotations

import os
import threading


def policy_permitted(policy: int, priority: int) -> bool:
    """Whether a thread of this process may switch itself to ``policy`` at ``priority`` (asked
    by a probe thread that ends at once, so that nothing else is left real-time)."""
    permitted: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, policy, os.sched_param(priority))
        except OSError:
            permitted.append(False)
        else:
            permitted.append(True)

    thread = threading.Thread(target=probe)
    thread.start()
    thread.join()
    return permitted[0]
