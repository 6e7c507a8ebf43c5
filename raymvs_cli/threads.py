"""CPU thread pools: how idle threads wait, and how many there are.

Two settings decide how raymvs shares a machine with other work:

1. The OpenMP waiting policy. torch's intra-op pool (GNU OpenMP on Linux) lets a thread that
   finished its share of a parallel region spin for a while before it sleeps. Alone on the
   machine that saves a wake-up; beside another CPU-bound process it burns the core the other
   process (or the pool's own late thread) needs, and every one of the depth stage's tens of
   thousands of small parallel regions waits for a descheduled thread: measured here, one
   320x256 depth map took 19x its time alone beside a second torch process, 2.5x with
   ``OMP_WAIT_POLICY=PASSIVE`` (threads sleep at once). The policy is read once, when the OpenMP
   runtime loads with torch, so :func:`passive_wait` runs when ``raymvs_cli`` is imported -
   before torch - unless the user set the variable (theirs wins) or torch was loaded first.
2. The thread count: torch's default (the usable cores), ``OMP_NUM_THREADS`` when the user sets
   it, or ``--threads N`` (:func:`use_threads`), for torch, OpenCV and COLMAP alike.
"""

from __future__ import annotations

import os
import sys

WAIT_POLICY = "PASSIVE"


def passive_wait() -> bool:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` for this process if the user has not chosen a policy and
    the OpenMP runtime has not loaded yet (torch not imported). Returns whether it is in effect."""
    if "OMP_WAIT_POLICY" not in os.environ and "torch" not in sys.modules:
        os.environ["OMP_WAIT_POLICY"] = WAIT_POLICY
    return os.environ.get("OMP_WAIT_POLICY", "").upper() == WAIT_POLICY


def requested_threads() -> int | None:
    """The thread count the user asked for (``OMP_NUM_THREADS``, which ``--threads`` sets), or
    None."""
    try:
        n = int(os.environ.get("OMP_NUM_THREADS", ""))
    except ValueError:
        return None
    return n if n > 0 else None


def colmap_threads(configured: int) -> int:
    """COLMAP's ``num_threads``: the configured count, or (-1 = all cores) the user's
    :func:`requested_threads` when set."""
    if configured > 0:
        return configured
    return requested_threads() or configured


def use_threads(n: int) -> None:
    """Run torch, OpenCV and COLMAP (via ``OMP_NUM_THREADS``) on ``n`` threads."""
    if n < 1:
        raise ValueError(f"thread count must be >= 1, got {n}")
    os.environ["OMP_NUM_THREADS"] = str(n)
    import cv2
    import torch

    torch.set_num_threads(n)
    cv2.setNumThreads(n)
