"""Seeds of a dataset: every random number of a sequence derives from labels, never from a clock.

A sequence's seed is :func:`derive_seed` of (scene, sequence index, base seed); its start frame,
its optional random cut and the random numbers of each frame derive from that seed and a purpose
label, so a file's bytes do not depend on which worker makes it, or when.
"""

from __future__ import annotations

import hashlib

SEED_BITS = 63  # sequence seeds are non-negative int64 (numpy and torch generators take them)


def derive_seed(*parts) -> int:
    """A 63-bit seed from any labels (sha256 of their ``repr`` joined by ``/``): stable across runs.

    >>> derive_seed("orbit", 0, 0) == derive_seed("orbit", 0, 0) != derive_seed("orbit", 1, 0)
    True
    """
    h = hashlib.sha256("/".join(repr(p) for p in parts).encode("utf-8")).digest()
    return int.from_bytes(h[:8], "little") & ((1 << SEED_BITS) - 1)


__all__ = ["SEED_BITS", "derive_seed"]
