"""The fixed train / val / test partition of Town map seeds.

Map seeds 0..9999 are split by their last digit: ``seed % 10 == 9`` is test, ``== 8`` is
validation, everything else is training (80 / 10 / 10). The rule depends on nothing but
the seed, so it is the same in every process and for every version of the generator, and
a test map can be named without generating it. Train on ``map_seeds("train")``, tune on
``"val"``, and report on ``"test"`` only.
"""

from __future__ import annotations

from numbers import Integral

SPLITS = ("train", "val", "test")
MAP_SEEDS = range(10_000)
_BY_LAST_DIGIT = {9: "test", 8: "val"}


def split_of(map_seed: int) -> str:
    """The split a map seed belongs to."""
    seed = _checked(map_seed)
    return _BY_LAST_DIGIT.get(seed % 10, "train")


def map_seeds(split: str, n: int | None = None) -> list[int]:
    """The first ``n`` seeds of a split, in increasing order (all of them by default)."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; accepted: {list(SPLITS)}")
    seeds = [s for s in MAP_SEEDS if split_of(s) == split]
    if n is None:
        return seeds
    if not 0 <= n <= len(seeds):
        raise ValueError(f"split {split!r} has {len(seeds)} map seeds; asked for {n}")
    return seeds[:n]


def _checked(map_seed: int) -> int:
    if isinstance(map_seed, bool) or not isinstance(map_seed, Integral) or int(map_seed) not in MAP_SEEDS:
        raise ValueError(f"map seeds are integers in [0, {len(MAP_SEEDS)}), got {map_seed!r}")
    return int(map_seed)
